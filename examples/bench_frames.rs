//! Times the Rust runtime on a model bundle with the tracker's encode-once schedule and prints
//! one JSON object on stdout (progress on stderr). Used by `benches/ort_compare.py`, which runs
//! onnxruntime on the same graphs and frames.
//!
//! ```sh
//! cargo build --release --example bench_frames
//! target/release/examples/bench_frames --model out/small_random --frames 8 --queries 64
//! ```
//!
//! Frames are synthetic noise at the network's input size (no resize), from a hash that
//! `ort_compare.py` reproduces bit for bit; queries are all in frame 0 at network pixel
//! `(37 i mod W, 11 i mod H)`. Times in milliseconds, medians over `--repeats`:
//! * `encode_ms`: encoder, one frame (one thread, a reused run state);
//! * `decode_ms`: decoder, one (query frame, target frame) pair (one thread);
//! * `pair_ms`: one target frame once tokens exist: decoder + [`PointTracker::match_pair`]
//!   (sampling, top-1 matching, bookkeeping), one thread;
//! * `video_ms`: the whole encode-once schedule as [`ModelTracker::track`] runs it (a
//!   [`PointTracker`] fed every frame at once: every frame encoded once, then one decoder run
//!   per target frame), with `--threads` frames / pairs in flight; `per_frame_ms` =
//!   `video_ms / (frames - 1)`;
//! * `naive_per_frame_ms`: the naive schedule, both images of the pair encoded for every
//!   pair, per target frame (encode query + encode target + decode + match), one thread;
//! * `stream_per_frame_ms`: a streaming [`PointTracker`] that already holds the query frame
//!   (its encoding cached) is given the target frames; their wall time divided by their count,
//!   with `--threads` frames / pairs in flight: what one more target frame costs;
//! * with `--three-d`, the pointmap graph too: `pointmap_ms` (one pair, one thread) and
//!   `stream3d_per_frame_ms` (as `stream_per_frame_ms`, pointmaps included).
//!
//! `--stream-only` times the streaming rows and each graph once per target frame (no
//! whole-video or naive schedule): the mode `benches/full_size.py` uses at 512x384.
//!
//! tract runs each graph on one thread in this build (tract-linalg's `multithread-mm` feature
//! is off); `--threads` is the tracker's parallelism across frames and pairs.
//!
//! [`ModelTracker::track`]: pointst3r::ModelTracker::track

use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use image::RgbImage;
use pointst3r::{Bundle, LoadOptions, Network, PointTracker, Query, TrackerOptions};

#[derive(Parser)]
#[command(about = "Time the pointst3r runtime on a bundle (JSON on stdout)")]
struct Args {
    /// Model bundle folder.
    #[arg(long)]
    model: std::path::PathBuf,
    /// Frames in the synthetic video (query frame 0 plus frames-1 target frames).
    #[arg(long, default_value_t = 8)]
    frames: usize,
    /// Queries, all in frame 0.
    #[arg(long, default_value_t = 64)]
    queries: usize,
    /// Repeats of every measurement (medians are reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Frames / pairs in flight in the whole-video schedule (worker threads).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Skip the naive schedule.
    #[arg(long)]
    no_naive: bool,
    /// Also load and time the pointmap graph (3D tracking).
    #[arg(long)]
    three_d: bool,
    /// Only the streaming rows and one run of each graph per target frame.
    #[arg(long)]
    stream_only: bool,
}

/// The shared synthetic frame: a 32-bit integer hash per (frame, x, y, channel), low byte.
/// `ort_compare.py` computes the same values with numpy uint32 arithmetic.
fn frame(f: u32, w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let v = |c: u32| {
            let mut k = x.wrapping_mul(73856093)
                ^ y.wrapping_mul(19349663)
                ^ (f * 3 + c).wrapping_mul(83492791);
            k ^= k >> 13;
            k = k.wrapping_mul(0x5bd1_e995);
            k ^= k >> 15;
            (k & 255) as u8
        };
        image::Rgb([v(0), v(1), v(2)])
    })
}

/// Appends targets 1.. of `all` (network pixels, rounded) and their visibility.
fn collect(all: &pointst3r::Tracks, tracks: &mut Vec<[i64; 2]>, visible: &mut Vec<bool>) {
    for t in 1..all.num_frames() {
        for q in 0..all.num_queries() {
            let p = all.get(q, t);
            let x = f64::from(p.x) - 0.5;
            let y = f64::from(p.y) - 0.5;
            tracks.push([x.round() as i64, y.round() as i64]);
            visible.push(p.visible);
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn main() -> Result<()> {
    let a = Args::parse();
    if a.frames < 2 || a.queries == 0 || a.repeats == 0 || a.threads == 0 {
        bail!("need --frames >= 2, --queries >= 1, --repeats >= 1, --threads >= 1");
    }
    let t0 = Instant::now();
    let bundle = Bundle::open(&a.model).with_context(|| format!("{}", a.model.display()))?;
    let net = Arc::new(Network::load_with(
        &bundle,
        LoadOptions {
            pointmap: a.three_d,
            ..Default::default()
        },
    )?);
    let load_s = t0.elapsed().as_secs_f64();
    let name = bundle.manifest().name.clone();
    let (w, h) = net.input_size();
    eprintln!("loaded {name} ({w}x{h}) in {load_s:.2} s");
    let frames: Vec<RgbImage> = (0..a.frames as u32).map(|f| frame(f, w, h)).collect();
    // Raster convention: network pixel centre j is raster j + 0.5 (frames are at the
    // network's size).
    let queries: Vec<Query> = (0..a.queries)
        .map(|i| Query {
            t: 0,
            x: ((i * 37) % w as usize) as f32 + 0.5,
            y: ((i * 11) % h as usize) as f32 + 0.5,
        })
        .collect();
    let size = (w, h);
    let one = TrackerOptions {
        threads: 1,
        ..TrackerOptions::default()
    };
    let video_opts = TrackerOptions {
        threads: a.threads,
        frames_hint: a.frames,
        ..TrackerOptions::default()
    };
    let mut session = net.session()?;

    let (mut enc, mut dec, mut pair, mut video, mut naive) =
        (vec![], vec![], vec![], vec![], vec![]);
    let mut tracks: Vec<[i64; 2]> = vec![];
    let mut visible: Vec<bool> = vec![];
    let (mut stream, mut stream3d, mut pmap) = (vec![], vec![], vec![]);
    let stream_opts = |three_d: bool| TrackerOptions {
        three_d,
        ..video_opts
    };
    for r in 0..a.repeats {
        // Streaming: the query frame first (untimed), then every target frame.
        for three_d in [false, true] {
            if three_d && !a.three_d {
                continue;
            }
            let mut pt = PointTracker::new(net.clone(), size, &queries, stream_opts(three_d))?;
            pt.push_frame(&frames[0])?;
            let ts = Instant::now();
            pt.push_frames(&frames[1..])?;
            let per = ms(ts) / (a.frames - 1) as f64;
            if three_d {
                stream3d.push(per);
            } else {
                stream.push(per);
                if r == 0 && a.stream_only {
                    let all = pt.tracks()?;
                    collect(&all, &mut tracks, &mut visible);
                }
            }
            eprintln!(
                "repeat {}/{}: streaming{} {per:.1} ms per target frame",
                r + 1,
                a.repeats,
                if three_d { " (3D)" } else { "" }
            );
        }
        if a.stream_only {
            let tq = net.encode_in(&mut session, &frames[0])?;
            for f in &frames[1..] {
                let te = Instant::now();
                let tt = net.encode_in(&mut session, f)?;
                enc.push(ms(te));
                let td = Instant::now();
                let out = net.decode_in(&mut session, &tq, &tt)?;
                dec.push(ms(td));
                if a.three_d {
                    let tp = Instant::now();
                    net.pointmap_in(&mut session, &tq, &tt, &out)?;
                    pmap.push(ms(tp));
                }
            }
            continue;
        }
        // The encode-once schedule over the whole video, as ModelTracker::track runs it.
        let tv = Instant::now();
        let mut pt = PointTracker::new(net.clone(), size, &queries, video_opts)?;
        pt.push_frames(&frames)?;
        let all = pt.tracks()?;
        video.push(ms(tv));
        if r == 0 {
            collect(&all, &mut tracks, &mut visible);
        }
        // Components, one thread: encoder per frame, decoder per pair, decoder + matching.
        let mut tokens = Vec::with_capacity(a.frames);
        for f in &frames {
            let te = Instant::now();
            tokens.push(net.encode_in(&mut session, f)?);
            enc.push(ms(te));
        }
        let mut pt = PointTracker::new(net.clone(), size, &queries, one)?;
        pt.push_frames(&frames[..2])?;
        for t in 1..a.frames {
            let td = Instant::now();
            let out = net.decode_in(&mut session, &tokens[0], &tokens[t])?;
            dec.push(ms(td));
            drop(out);
            let tp = Instant::now();
            let out = net.decode_in(&mut session, &tokens[0], &tokens[t])?;
            pt.match_pair(0, 1, &out, None)?;
            pair.push(ms(tp));
        }
        // The naive schedule: both images encoded for every pair.
        if !a.no_naive {
            for f in &frames[1..] {
                let tn = Instant::now();
                let tq = net.encode_in(&mut session, &frames[0])?;
                let tt = net.encode_in(&mut session, f)?;
                let out = net.decode_in(&mut session, &tq, &tt)?;
                pt.match_pair(0, 1, &out, None)?;
                naive.push(ms(tn));
            }
        }
        eprintln!("repeat {}/{} done", r + 1, a.repeats);
    }
    let video_ms = if a.stream_only {
        f64::NAN
    } else {
        median(&mut video)
    };
    let opt = |v: &mut Vec<f64>| -> serde_json::Value {
        if v.is_empty() {
            serde_json::Value::Null
        } else {
            median(v).into()
        }
    };
    let out = serde_json::json!({
        "runtime": "pointst3r (tract-onnx 0.23.10)",
        "model": name,
        "input": [w, h],
        "threads": a.threads,
        "matcher_isa": pointst3r::matcher::Isa::detect().name(),
        "frames": a.frames,
        "queries": a.queries,
        "repeats": a.repeats,
        "load_s": load_s,
        "encode_ms": median(&mut enc),
        "decode_ms": median(&mut dec),
        "pair_ms": opt(&mut pair),
        "video_ms": if a.stream_only { serde_json::Value::Null } else { video_ms.into() },
        "per_frame_ms": if a.stream_only {
            serde_json::Value::Null
        } else {
            (video_ms / (a.frames - 1) as f64).into()
        },
        "stream_per_frame_ms": opt(&mut stream),
        "stream3d_per_frame_ms": opt(&mut stream3d),
        "pointmap_ms": opt(&mut pmap),
        "naive_per_frame_ms": if a.no_naive || a.stream_only {
            serde_json::Value::Null
        } else {
            median(&mut naive).into()
        },
        "tracks": tracks,
        "visible": visible,
    });
    println!("{out}");
    Ok(())
}
