//! `pointst3r show`: a dataset's ground-truth tracks drawn over its frames.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use pointst3r::data::{self};
use pointst3r::io::{self};
use pointst3r::viz;

use super::{check_output, DatasetArgs};

#[derive(Args)]
pub struct ShowArgs {
    #[command(flatten)]
    dataset: DatasetArgs,
    /// Video to draw: its name or its index.
    #[arg(long, default_value = "0")]
    video: String,
    /// Output: `.gif` (animated) or `.png` (a strip of frames).
    #[arg(long)]
    out: PathBuf,
    /// Draw at most this many tracks (evenly spaced through the dataset's order).
    #[arg(long, default_value_t = 64)]
    max_tracks: usize,
    /// Trail length in frames.
    #[arg(long, default_value_t = 8)]
    trail: usize,
    /// Scale of the output relative to the stored frames.
    #[arg(long, default_value_t = 1.0)]
    scale: f32,
    /// Frames per second of the GIF.
    #[arg(long, default_value_t = 10)]
    fps: u32,
    /// Frames in the PNG strip.
    #[arg(long, default_value_t = 6)]
    strip_frames: usize,
    /// Replace the output file if it exists.
    #[arg(long)]
    force: bool,
}

pub fn cmd_show(a: ShowArgs) -> Result<()> {
    let ds_path = a.dataset.dataset.as_path();
    check_output(&a.out, a.force, &[ds_path])?;
    let ds = data::open(ds_path, a.dataset.format)
        .with_context(|| format!("opening dataset {}", ds_path.display()))?;
    let index = match (0..ds.len()).find(|&i| ds.name(i) == a.video) {
        Some(i) => i,
        None => match a.video.parse::<usize>() {
            Ok(i) if i < ds.len() => i,
            _ => bail!(
                "{}: no video named or numbered `{}` (it has {} videos, the first `{}`)",
                ds_path.display(),
                a.video,
                ds.len(),
                if ds.is_empty() { "" } else { ds.name(0) }
            ),
        },
    };
    if !(a.scale > 0.0 && a.scale <= 8.0) {
        bail!("--scale {} must be in (0, 8]", a.scale);
    }
    let video = ds.video(index)?;
    let style = viz::Style {
        trail: a.trail,
        scale: a.scale,
        radius: (3.0 * a.scale).max(2.0),
    };
    draw_video(
        &video,
        ds.path(),
        &a.out,
        &style,
        a.max_tracks,
        a.fps,
        a.strip_frames,
    )?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

pub(crate) fn draw_video(
    video: &data::Video,
    source: &Path,
    out: &Path,
    style: &viz::Style,
    max_tracks: usize,
    fps: u32,
    strip_frames: usize,
) -> Result<()> {
    let n = video.num_tracks();
    let keep: Vec<usize> = if n <= max_tracks {
        (0..n).collect()
    } else {
        (0..max_tracks).map(|k| k * n / max_tracks).collect()
    };
    let tracks = video.tracks.select(ndarray::Axis(0), &keep);
    let occ = video.occluded.select(ndarray::Axis(0), &keep);
    let frames = (0..video.num_frames()).map(|t| video.frames.get(t, source));
    let drawn = viz::render(frames, tracks.view(), occ.view(), style)?;
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("gif") => viz::write_gif(out, &drawn, fps)?,
        Some("png") => {
            let img = viz::strip(&drawn, strip_frames, 3).context("the video has no frames")?;
            io::save_png_atomic(&img, out).with_context(|| format!("writing {}", out.display()))?;
        }
        _ => bail!("{}: the output must end in .gif or .png", out.display()),
    }
    Ok(())
}
