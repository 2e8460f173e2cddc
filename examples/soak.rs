//! Soak benchmark of the streaming tracker: `PointTracker::push_frame` on a long stream (the
//! bundled clip looped), an 8x8 grid of queries on frame 0 plus one query starting at frame
//! 100, RSS sampled every `--every` frames. Shows whether memory and throughput stay flat over
//! hours of video. Not a test: it prints what it measured.
//!
//!   cargo run --release --example soak -- [--frames 10000] [--every 500] [--threads 2]
//!       [--history 1000] [--churn 0] [--lookback 4] [--model DIR]
//!
//! `--history K`: frames of points the tracker keeps (`TrackerOptions::history`; 0 keeps all).
//! `--churn N`: every N frames the oldest 16 of the grid's queries are removed and 16 new ones
//! added at the current frame (`remove_queries` / `add_queries`, `TrackerOptions::lookback` =
//! `--lookback`, default 4): slots are reused, so the buffers must not grow. (Each query frame
//! still alive costs one decoder run per new frame, so the grid's four generations cost about
//! four times the plain soak's per frame.)
//!
//! Output: one row per sample (frames pushed, RSS, frames whose encoder tokens are kept,
//! median ms per frame over the last interval), then the growth between the first sample after
//! warm-up and the last.

use std::time::Instant;

use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};

fn status_kib(key: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = arg(&args, "--frames", 10_000);
    let every: usize = arg(&args, "--every", 500).max(1);
    let threads: usize = arg(&args, "--threads", 2);
    let history: usize = arg(&args, "--history", 1000);
    let churn: usize = arg(&args, "--churn", 0);
    let lookback: usize = arg(&args, "--lookback", 4);
    let model: String = arg(&args, "--model", "models/pointst3r-small".to_string());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut clip = Vec::new();
    for t in 0.. {
        let p = root.join(format!("assets/clip/{t:05}.jpg"));
        if !p.exists() {
            break;
        }
        clip.push(pointst3r::io::imageio::read_rgb(&p)?);
    }
    anyhow::ensure!(!clip.is_empty(), "no frames in assets/clip");
    let (w, h) = clip[0].dimensions();
    let mut queries: Vec<Query> = (0..64)
        .map(|k| Query {
            t: 0,
            x: (k % 8) as f32 * w as f32 / 8.0 + w as f32 / 16.0,
            y: (k / 8) as f32 * h as f32 / 8.0 + h as f32 / 16.0,
        })
        .collect();
    queries.push(Query {
        t: 100.min(frames.saturating_sub(1)),
        x: w as f32 / 2.0,
        y: h as f32 / 2.0,
    });
    let net = Network::load(&Bundle::open(&model)?)?;
    let opts = TrackerOptions {
        threads,
        frames_hint: frames,
        history: (history > 0).then_some(history),
        lookback: (churn > 0).then_some(lookback),
        ..TrackerOptions::default()
    };
    let mut tracker = PointTracker::new(net.into(), (w, h), &queries, opts)?;
    println!(
        "soak: {frames} frames of {w}x{h} (assets/clip looped), {} queries, {threads} threads, history {}, churn {}, {model}, CPU {}",
        queries.len(),
        if history > 0 { history.to_string() } else { "all".into() },
        if churn > 0 { format!("16 queries every {churn} frames (lookback {lookback})") } else { "none".into() },
        pointst3r::runtime::cpu::cpu_name()
    );
    println!("| frames | RSS MiB | kept tokens | kept frames of points | slots | ms/frame (median of interval) |");
    println!("|---|---|---|---|---|---|");
    // Churn: the grid's slots in the order they were started (the oldest is replaced next).
    let mut order: std::collections::VecDeque<usize> = (0..64).collect();
    let mut added = 0usize;
    let mut times = Vec::with_capacity(every);
    let mut samples: Vec<(usize, f64, f64)> = Vec::new();
    let start = Instant::now();
    for t in 0..frames {
        let t0 = Instant::now();
        tracker.push_frame(&clip[t % clip.len()])?;
        if churn > 0 && t > 0 && t % churn == 0 {
            let mut old: Vec<usize> = order.drain(..16).collect();
            tracker.remove_queries(&old)?;
            // Points spread over the frame, each generation somewhere else.
            let pts: Vec<(f32, f32)> = (added..added + 16)
                .map(|a| {
                    (
                        (a * 37 % 97) as f32 / 97.0 * w as f32,
                        (a * 53 % 89) as f32 / 89.0 * h as f32,
                    )
                })
                .collect();
            let slots = tracker.add_queries(&pts)?;
            old.sort_unstable();
            anyhow::ensure!(slots == old, "slots {slots:?} instead of the freed {old:?}");
            order.extend(slots);
            added += 16;
        }
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        if (t + 1) % every == 0 || t + 1 == frames {
            let rss = status_kib("VmRSS:") as f64 / 1024.0;
            let ms = median(&mut times);
            times.clear();
            println!(
                "| {} | {rss:.1} | {} | {} | {} | {ms:.1} |",
                t + 1,
                tracker.kept_tokens(),
                t + 1 - tracker.first_kept_frame(),
                tracker.num_queries()
            );
            samples.push((t + 1, rss, ms));
        }
    }
    let p = tracker.frame(frames - 1).expect("the newest frame is kept")[0];
    anyhow::ensure!(!p.is_pending(), "the last frame was not tracked");
    // Growth from the first sample after the late query's frame to the last.
    if let (Some(a), Some(b)) = (samples.iter().find(|s| s.0 > 100), samples.last()) {
        println!(
            "from frame {} to {}: RSS {:+.1} MiB ({:.1} KiB per frame; the track buffer alone is {} B per frame), ms/frame {:.1} -> {:.1}; total {:.0} s",
            a.0,
            b.0,
            b.1 - a.1,
            (b.1 - a.1) * 1024.0 / (b.0 - a.0).max(1) as f64,
            queries.len() * std::mem::size_of::<pointst3r::TrackPoint>(),
            a.2,
            b.2,
            start.elapsed().as_secs_f64()
        );
    }
    println!("peak RSS {:.1} MiB", status_kib("VmHWM:") as f64 / 1024.0);
    Ok(())
}
