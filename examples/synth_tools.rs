//! Tools for tuning and inspecting the synthetic generator (`src/synth`), beside the
//! `pointst3r synth` command:
//!
//! ```sh
//! cargo run --release --example synth_tools -- measure [--preset val] [--videos 4]
//! cargo run --release --example synth_tools -- stats
//! cargo run --release --example synth_tools -- preview --out DIR [--videos 3] [--frames 12]
//! cargo run --release --example synth_tools -- frames --video 3 --out DIR
//! ```
//!
//! `measure` generates videos (files included, into a temporary folder) and prints
//! videos/minute and the annotations' statistics (tracks per video, dynamic, occluded and
//! out-of-frame shares, MB per video); `stats` prints per-video occlusion statistics of the
//! `val` preset's scenes at 128x96 (fast, for tuning the presets); `preview` writes a small
//! dataset; `frames` writes the first, middle and last frame of one `val` video as PNGs, with
//! and without its tracks drawn (green: visible static, blue: visible dynamic, red: occluded).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use pointst3r::synth::{generate, render_video, SynthConfig, SynthVideo};
use rayon::prelude::*;

#[derive(Parser)]
#[command(about = "Tuning and inspection tools for the synthetic generator")]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Generation speed and annotation statistics of a preset.
    Measure {
        #[arg(long, default_value = "val")]
        preset: String,
        #[arg(long, default_value_t = 4)]
        videos: usize,
    },
    /// Per-video occlusion statistics of the val preset's scenes at 128x96.
    Stats,
    /// A small val-preset dataset.
    Preview {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 3)]
        videos: usize,
        #[arg(long, default_value_t = 12)]
        frames: usize,
    },
    /// Three frames of one val video as PNGs, with and without its tracks.
    Frames {
        #[arg(long)]
        video: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> Result<()> {
    match Args::parse().cmd {
        Cmd::Measure { preset, videos } => measure(&preset, videos),
        Cmd::Stats => stats(),
        Cmd::Preview {
            out,
            videos,
            frames,
        } => {
            let cfg = SynthConfig {
                videos,
                frames,
                ..SynthConfig::preset("val")?
            };
            generate(&cfg, &out, &|n| eprintln!("done {n}"))?;
            Ok(())
        }
        Cmd::Frames { video, out } => frames(video, &out),
    }
}

fn measure(preset: &str, n: usize) -> Result<()> {
    let cfg = SynthConfig {
        videos: n,
        ..SynthConfig::preset(preset)?
    };
    let d = tempfile::tempdir()?;
    let root = d.path().join("ds");
    let start = std::time::Instant::now();
    generate(&cfg, &root, &|_| {})?;
    let s = start.elapsed().as_secs_f64();
    println!(
        "{preset}: {n} videos in {s:.1} s = {:.2} videos/minute on {} threads",
        n as f64 * 60.0 / s,
        rayon::current_num_threads()
    );
    let ds = pointst3r::data::synth::open(&root)?;
    let (mut tracks, mut dynamic, mut occ, mut dyn_occ, mut oof, mut cells, mut dyn_cells) =
        (0, 0, 0, 0, 0, 0, 0);
    for i in 0..ds.len() {
        let v = ds.video(i)?;
        let dy = v
            .dynamic
            .as_ref()
            .context("synthetic video without dynamic labels")?;
        tracks += v.num_tracks();
        dynamic += dy.iter().filter(|&&d| d).count();
        for (r, row) in v.occluded.outer_iter().enumerate() {
            let o = row.iter().filter(|&&o| o).count();
            occ += o;
            cells += row.len();
            if dy[r] {
                dyn_occ += o;
                dyn_cells += row.len();
            }
        }
        let path = root.join(ds.name(i)).join("annotations.npz");
        let mut z = pointst3r::io::npz::NpzReader::open(&path)?;
        oof += z
            .read_bool("out_of_frame", 2)?
            .iter()
            .filter(|&&o| o)
            .count();
    }
    println!(
        "{preset}: {:.1} tracks/video, dynamic share {:.3}, occluded share {:.3} (dynamic tracks \
         {:.3}, static {:.3}), out-of-frame share {:.3}, {:.1} MB/video",
        tracks as f64 / n as f64,
        dynamic as f64 / tracks as f64,
        occ as f64 / cells as f64,
        dyn_occ as f64 / dyn_cells.max(1) as f64,
        (occ - dyn_occ) as f64 / (cells - dyn_cells).max(1) as f64,
        oof as f64 / cells as f64,
        walk_size(&root)? as f64 / 1e6 / n as f64
    );
    Ok(())
}

fn walk_size(p: &Path) -> Result<u64> {
    if p.is_dir() {
        let mut total = 0;
        for e in std::fs::read_dir(p)? {
            total += walk_size(&e?.path())?;
        }
        Ok(total)
    } else {
        Ok(std::fs::metadata(p)?.len())
    }
}

fn stats() -> Result<()> {
    let cfg = SynthConfig {
        width: 128,
        height: 96,
        supersample: 1,
        ..SynthConfig::preset("val")?
    };
    let vids: Vec<SynthVideo> = (0..12)
        .into_par_iter()
        .map(|i| render_video(&cfg, i))
        .collect::<pointst3r::Result<_>>()?;
    for v in &vids {
        let n = v.num_tracks() as f64 * v.num_frames() as f64;
        let dy: Vec<usize> = (0..v.num_tracks()).filter(|&i| v.dynamic[i]).collect();
        let dyn_occ = dy
            .iter()
            .map(|&i| v.occluded.row(i).iter().filter(|&&o| o).count())
            .sum::<usize>() as f64
            / (dy.len().max(1) * v.num_frames()) as f64;
        println!(
            "{}: K={} dynamic {:.2} occluded {:.2} (dynamic {:.2}) out-of-frame {:.2}",
            v.name,
            v.num_objects(),
            dy.len() as f64 / v.num_tracks() as f64,
            v.occluded.iter().filter(|&&o| o).count() as f64 / n,
            dyn_occ,
            v.out_of_frame.iter().filter(|&&o| o).count() as f64 / n,
        );
    }
    Ok(())
}

fn frames(video: usize, out: &Path) -> Result<()> {
    let cfg = SynthConfig::preset("val")?;
    let v = render_video(&cfg, video)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    for t in [0, v.num_frames() / 2, v.num_frames() - 1] {
        v.frames[t].save(out.join(format!("{}_{t:02}.png", v.name)))?;
        let mut img = v.frames[t].clone();
        for i in 0..v.num_tracks() {
            if v.out_of_frame[[i, t]] {
                continue;
            }
            let (x, y) = (v.tracks_2d[[i, t, 0]] as i64, v.tracks_2d[[i, t, 1]] as i64);
            let c = match (v.occluded[[i, t]], v.dynamic[i]) {
                (true, _) => [255, 0, 0],
                (false, false) => [0, 255, 0],
                (false, true) => [0, 128, 255],
            };
            for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
                let (px, py) = (x + dx, y + dy);
                if px >= 0 && py >= 0 && px < img.width() as i64 && py < img.height() as i64 {
                    img.put_pixel(px as u32, py as u32, image::Rgb(c));
                }
            }
        }
        img.save(out.join(format!("{}_{t:02}_tracks.png", v.name)))?;
    }
    println!("wrote 6 PNGs of {} under {}", v.name, out.display());
    Ok(())
}
