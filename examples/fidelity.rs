//! Fidelity of one bundle to another on real frames, without scoring a whole dataset (which
//! at full size takes hours: query mode `first` means a decoder run per query frame and
//! target frame): an 8 x 8 grid of queries in frame 0 of the dataset's first video tracked
//! through its first `--frames` frames by both bundles, and the mean descriptor cosine over
//! four pairs of that video (`pointst3r::report::descriptor_cosine`, as `pointst3r report`).
//!
//! ```sh
//! cargo run --release --example fidelity -- --dataset data/val1 --reference out/full --model out/full-int8 --frames 13
//! ```
//! Prints one JSON line: shares of query x target points within 0 / 1 / 2 px of the
//! reference's, visibility agreement, descriptor cosine.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Parser;
use pointst3r::data::{self, Format};
use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};

#[derive(Parser)]
#[command(about = "Track and descriptor agreement of a bundle with a reference bundle")]
struct Args {
    #[arg(long)]
    dataset: PathBuf,
    /// The reference bundle (usually fp32).
    #[arg(long)]
    reference: PathBuf,
    /// The bundle compared with it.
    #[arg(long)]
    model: PathBuf,
    /// Frames of the first video tracked (query frame 0 included).
    #[arg(long, default_value_t = 13)]
    frames: usize,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let ds = data::open(&a.dataset, Format::Auto)?;
    let video = ds.video(0)?;
    let n = a.frames.min(video.num_frames());
    let frames = (0..n)
        .map(|t| video.frames.get(t, ds.path()))
        .collect::<Result<Vec<_>, _>>()?;
    let (w, h) = video.frames.size();
    let queries: Vec<Query> = (0..64)
        .map(|k| Query {
            t: 0,
            x: ((k % 8) as f32 + 0.5) * w as f32 / 8.0,
            y: ((k / 8) as f32 + 0.5) * h as f32 / 8.0,
        })
        .collect();
    let mut nets = Vec::new();
    let mut tracks = Vec::new();
    for dir in [&a.reference, &a.model] {
        let bundle = Bundle::open(dir).with_context(|| format!("{}", dir.display()))?;
        let net = Arc::new(Network::load(&bundle)?);
        eprintln!("{}: tracking {} frames", dir.display(), n);
        let mut pt = PointTracker::new(net.clone(), (w, h), &queries, TrackerOptions::default())?;
        pt.push_frames(&frames)?;
        tracks.push(pt.tracks()?);
        drop(pt);
        nets.push(Arc::try_unwrap(net).map_err(|_| anyhow::anyhow!("network still shared"))?);
    }
    let (mut total, mut same, mut w1, mut w2, mut vis) = (0usize, 0usize, 0usize, 0usize, 0usize);
    for t in 1..n {
        for q in 0..queries.len() {
            let (p, r) = (tracks[1].get(q, t), tracks[0].get(q, t));
            let d = (p.x - r.x).abs().max((p.y - r.y).abs());
            total += 1;
            same += usize::from(d < 0.5);
            w1 += usize::from(d <= 1.0);
            w2 += usize::from(d <= 2.0);
            vis += usize::from(p.visible == r.visible);
        }
    }
    eprintln!("descriptor cosine over four pairs");
    let cos = pointst3r::report::descriptor_cosine(&a.dataset, &nets[0], &nets[1])?;
    let share = |k: usize| k as f64 / total.max(1) as f64;
    println!(
        "{}",
        serde_json::json!({
            "reference": a.reference, "model": a.model, "frames": n, "queries": queries.len(),
            "points": total, "identical": share(same), "within_1px": share(w1),
            "within_2px": share(w2), "visibility_agreement": share(vis), "desc_cosine": cos,
        })
    );
    Ok(())
}
