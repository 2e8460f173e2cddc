//! `pointst3r track`: points tracked through a video with a model bundle.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::io::frames::FrameSource;
use pointst3r::io::{self, tracks};
use pointst3r::{viz, Network, PointTracker, TrackerOptions};

use super::{bar, check_output, open_model, warn_if_slow, DecodeArgs};

#[derive(Args)]
pub struct TrackArgs {
    /// Model bundle (a folder with model.json); default: the committed models/pointst3r-small.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which committed variant of the default model (without --model): fp32, fp16 or int8.
    #[arg(long, value_parser = ["fp32", "fp16", "int8"], conflicts_with = "model")]
    precision: Option<String>,
    /// A folder of JPEG/PNG frames (name order) or a video file (decoded by ffmpeg).
    #[arg(long)]
    frames: PathBuf,
    /// Queries: a CSV of `t,x,y` rows, raster pixels of the original frames.
    #[arg(long, conflicts_with = "grid", required_unless_present = "grid")]
    queries: Option<PathBuf>,
    /// Queries: an N x N grid over frame --grid-frame.
    #[arg(long)]
    grid: Option<usize>,
    /// The frame the --grid queries start in.
    #[arg(long, default_value_t = 0, requires = "grid")]
    grid_frame: usize,
    /// Tracks output: .csv, .json or .npz (layouts in the README).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overlay picture: an animated .gif, a .png strip of 6 frames, or a folder (no extension)
    /// to fill with one PNG per frame.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Also output each point's 3D position in the query frame's camera (runs the pointmap graph).
    #[arg(long = "3d")]
    three_d: bool,
    /// Sub-pixel refinement of each match (off in the paper's procedure).
    #[arg(long)]
    refine: bool,
    #[command(flatten)]
    decode: DecodeArgs,
    /// Pairs in flight at once (default: the number of cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Trail length in the overlay, in frames.
    #[arg(long, default_value_t = 8)]
    trail: usize,
    /// Frames per second of the overlay GIF.
    #[arg(long, default_value_t = 10)]
    fps: u32,
    /// Replace output files that already exist.
    #[arg(long)]
    force: bool,
}

pub fn cmd_track(a: TrackArgs) -> Result<()> {
    let start = std::time::Instant::now();
    let src = FrameSource::open(&a.frames)
        .with_context(|| format!("opening frames {}", a.frames.display()))?;
    let size = src.size();
    let queries = match (&a.queries, a.grid) {
        (Some(q), _) => tracks::read_queries(q, size)
            .with_context(|| format!("reading queries {}", q.display()))?,
        (None, Some(n)) => {
            if n == 0 || n > 1000 {
                bail!("--grid {n}: give 1 to 1000 points per side");
            }
            tracks::grid_queries(n, a.grid_frame, size)
        }
        (None, None) => bail!("give --queries FILE or --grid N"),
    };
    let mut inputs: Vec<&Path> = vec![a.frames.as_path()];
    if let Some(q) = &a.queries {
        inputs.push(q);
    }
    if a.out.is_none() && a.viz.is_none() {
        bail!("nothing to write: give --out tracks.csv|.json|.npz and/or --viz out.gif|DIR");
    }
    if let Some(o) = &a.out {
        check_output(o, a.force, &inputs)?;
        let ext = o.extension().and_then(|e| e.to_str()).unwrap_or("");
        if !["csv", "json", "npz"].contains(&ext.to_ascii_lowercase().as_str()) {
            bail!(
                "{}: the tracks file must end in .csv, .json or .npz",
                o.display()
            );
        }
    }
    let viz_ext = a
        .viz
        .as_ref()
        .and_then(|v| v.extension())
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let viz_dir = a
        .viz
        .as_ref()
        .is_some_and(|v| v.is_dir() || viz_ext.is_none());
    if let Some(e) = viz_ext.as_deref().filter(|_| !viz_dir) {
        if e != "gif" && e != "png" {
            bail!("--viz: give an animated .gif, a .png strip, or a folder (no extension)");
        }
    }
    if let Some(v) = &a.viz {
        if viz_dir {
            if v.is_dir() && std::fs::read_dir(v)?.next().is_some() && !a.force {
                bail!(
                    "{}: the folder is not empty (pass --force to write into it)",
                    v.display()
                );
            }
        } else {
            check_output(v, a.force, &inputs)?;
        }
    }
    let decode = a.decode.decode()?;
    let (lag, note) = a.decode.lag_for(&decode, queries.len(), src.len_hint())?;
    if let Some(n) = note {
        eprintln!("note: {n}");
    }
    let mut opts = TrackerOptions {
        three_d: a.three_d,
        refine: a.refine,
        decode,
        lag,
        frames_hint: src.len_hint().unwrap_or(0),
        ..TrackerOptions::default()
    };
    if let Some(n) = a.threads {
        opts.threads = n.max(1);
    }
    let bundle = open_model(a.model.as_deref(), a.precision.as_deref())?;
    let dir = bundle.dir().to_path_buf();
    warn_if_slow(&bundle);
    let (iw, ih) = bundle.input_size();
    eprintln!(
        "model {} takes {iw}x{ih} frames; the video's {}x{} are resized to it",
        bundle.manifest().name,
        size.0,
        size.1
    );
    if let Some(w) = bundle.aspect_warning(size) {
        eprintln!("pointst3r: warning: {w}");
    }
    let net = Network::load_with(&bundle, opts.load_options())
        .with_context(|| format!("loading model bundle {}", dir.display()))?;
    let loaded = start.elapsed();
    let mut tracker = PointTracker::new(net.into(), size, &queries, opts)?;
    let pb = match src.len_hint() {
        Some(t) => bar(PointTracker::pairs_needed(&queries, t) as u64, "track"),
        None => {
            let pb = ProgressBar::new_spinner();
            pb.set_style(
                ProgressStyle::with_template("{spinner} {pos} frame pairs decoded ({per_sec})")
                    .expect("valid template"),
            );
            pb
        }
    };
    let p = pb.clone();
    tracker.on_pair(move || p.inc(1));
    let mut chunk = Vec::with_capacity(opts.threads);
    for frame in src.frames()? {
        chunk.push(frame?);
        if chunk.len() == opts.threads {
            tracker.push_frames(&chunk)?;
            chunk.clear();
        }
    }
    if !chunk.is_empty() {
        tracker.push_frames(&chunk)?;
    }
    pb.finish_and_clear();
    let tracks = tracker.tracks()?;
    let secs = (start.elapsed() - loaded).as_secs_f64();
    let frames = tracks.num_frames();
    if let Some(o) = &a.out {
        tracks::write_tracks(o, &tracks, &queries, size, a.three_d)
            .with_context(|| format!("writing {}", o.display()))?;
        eprintln!("wrote {}", o.display());
    }
    if let Some(v) = &a.viz {
        let pred = tracks.to_prediction();
        let style = viz::Style {
            trail: a.trail,
            ..Default::default()
        };
        let images = viz::render(
            src.frames()?,
            pred.tracks.view(),
            pred.occluded.view(),
            &style,
        )?;
        if viz_dir {
            std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
            for (t, img) in images.iter().enumerate() {
                let p = v.join(format!("{t:05}.png"));
                io::save_png_atomic(img, &p).with_context(|| format!("writing {}", p.display()))?;
            }
        } else if viz_ext.as_deref() == Some("png") {
            let img = viz::strip(&images, 6, 3).context("no frames to draw")?;
            io::save_png_atomic(&img, v).with_context(|| format!("writing {}", v.display()))?;
        } else {
            viz::write_gif(v, &images, a.fps)?;
        }
        eprintln!("wrote {}", v.display());
    }
    eprintln!(
        "tracked {} queries through {} frames of {}x{} in {:.2} s ({:.1} frames/s; model load {:.2} s)",
        queries.len(),
        frames,
        size.0,
        size.1,
        secs,
        frames as f64 / secs.max(1e-9),
        loaded.as_secs_f64()
    );
    Ok(())
}
