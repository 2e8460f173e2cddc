//! `pointst3r synth`: synthetic dynamic scenes with exact ground truth.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use pointst3r::data::{self, Format};
use pointst3r::{synth, viz};

use super::bar;
use super::show::draw_video;

#[derive(Args)]
pub struct SynthArgs {
    /// Output folder (must not exist, or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Start from a preset: `val` (the fixed benchmark) or `train`; flags override its values.
    #[arg(long)]
    preset: Option<String>,
    /// Number of videos.
    #[arg(long)]
    videos: Option<usize>,
    /// Frames per video.
    #[arg(long)]
    frames: Option<usize>,
    /// Frame width in pixels.
    #[arg(long)]
    width: Option<usize>,
    /// Frame height in pixels.
    #[arg(long)]
    height: Option<usize>,
    /// Tracks per video.
    #[arg(long)]
    tracks: Option<usize>,
    /// Moving objects per video, `N` or `MIN-MAX`.
    #[arg(long)]
    objects: Option<String>,
    /// Random seed (the output is a function of the options and the seed only).
    #[arg(long)]
    seed: Option<u64>,
    /// Share of videos with a static camera, in [0, 1].
    #[arg(long)]
    static_camera_share: Option<f64>,
    /// Share of tracks on moving objects, in [0, 1].
    #[arg(long)]
    dynamic_share: Option<f64>,
    /// Folder of photographs (JPEG/PNG) to crop textures from, besides procedural ones.
    #[arg(long)]
    textures: Option<PathBuf>,
    /// Share of surfaces textured with photographs when --textures is given, in [0, 1].
    #[arg(long)]
    photo_share: Option<f64>,
    /// Rays per pixel along each axis for anti-aliasing (1 = none, at most 4).
    #[arg(long)]
    supersample: Option<usize>,
    /// Also draw each video's ground truth to `<video>/preview.gif`.
    #[arg(long)]
    preview: bool,
}

pub fn cmd_synth(a: SynthArgs) -> Result<()> {
    let mut cfg = match &a.preset {
        Some(p) => synth::SynthConfig::preset(p)?,
        None => synth::SynthConfig::default(),
    };
    if let Some(v) = a.videos {
        cfg.videos = v;
    }
    if let Some(v) = a.frames {
        cfg.frames = v;
    }
    if let Some(v) = a.width {
        cfg.width = v;
    }
    if let Some(v) = a.height {
        cfg.height = v;
    }
    if let Some(v) = a.tracks {
        cfg.tracks = v;
    }
    if let Some(o) = &a.objects {
        cfg.objects = parse_range(o).with_context(|| format!("--objects {o}"))?;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.static_camera_share {
        cfg.static_camera_share = v;
    }
    if let Some(v) = a.dynamic_share {
        cfg.dynamic_share = v;
    }
    if let Some(v) = a.photo_share {
        cfg.photo_share = v;
    }
    if let Some(v) = a.supersample {
        cfg.supersample = v;
    }
    if a.textures.is_some() {
        cfg.textures = a.textures.clone();
    }
    let pb = bar(cfg.videos as u64, "synth");
    let start = std::time::Instant::now();
    synth::generate(&cfg, &a.out, &|name: &str| {
        pb.set_message(name.to_string());
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "wrote {} videos of {} frames at {}x{} to {} in {:.1} s ({:.1} videos/minute)",
        cfg.videos,
        cfg.frames,
        cfg.width,
        cfg.height,
        a.out.display(),
        secs,
        cfg.videos as f64 * 60.0 / secs.max(1e-9)
    );
    if a.preview {
        let ds = data::open(&a.out, Format::Synth)?;
        let pb = bar(ds.len() as u64, "preview");
        for i in 0..ds.len() {
            let video = ds.video(i)?;
            let out = a.out.join(&video.name).join("preview.gif");
            draw_video(
                &video,
                ds.path(),
                &out,
                &viz::Style {
                    scale: 0.5,
                    ..Default::default()
                },
                64,
                10,
                6,
            )?;
            pb.inc(1);
        }
        pb.finish_and_clear();
    }
    Ok(())
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (lo, hi) = match s.split_once('-') {
        Some((a, b)) => (a.trim().parse()?, b.trim().parse()?),
        None => {
            let n = s.trim().parse()?;
            (n, n)
        }
    };
    if lo > hi {
        bail!("the minimum {lo} is above the maximum {hi}");
    }
    Ok((lo, hi))
}
