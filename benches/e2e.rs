//! End-to-end runtime latency on a model bundle, one thread:
//! * `e2e/load/open+load`: `Bundle::open` (with checksums) + `Network::load` (tract parses and
//!   optimises the encoder and decoder graphs);
//! * `e2e/encode/frame`: preprocessing + the encoder, one frame;
//! * `e2e/decode/pair`: the decoder, one (query frame, target frame) pair;
//! * `e2e/match_pair/Q`: everything after the decoder for one target frame (planar copies,
//!   bilinear sampling of Q queries, the top-1 matcher, visibility, bookkeeping);
//! * `e2e/target_frame/Q`: one target frame once its tokens exist, decoder + `match_pair`:
//!   what `ModelTracker::track` does per target frame;
//! * `e2e/push_frame/Q`: streaming, a new frame arrives: encoder + decoder + `match_pair`
//!   (`PointTracker::push_frame`);
//!
//! at Q = 1, 64 and 1024 queries, all in the query frame.
//!
//! ```sh
//! POINTST3R_BENCH_MODEL=out/small_random cargo bench --bench e2e -- --quick
//! ```
//! The bundle is `$POINTST3R_BENCH_MODEL`, else `models/pointst3r-small`; without one the bench
//! prints that it was skipped and measures nothing. Sample counts are small (10 samples, short
//! measurement times): a decoder run takes tens to hundreds of milliseconds on a small CPU.
//! tract runs single-threaded in this build, as does the matcher.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, SamplingMode};
use image::RgbImage;
use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};

/// Synthetic noise at the network's input size (the same frames as `examples/bench_frames.rs`
/// and `benches/ort_compare.py`).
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

fn bundle_dir() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("POINTST3R_BENCH_MODEL") {
        return Some(PathBuf::from(p));
    }
    let default = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/pointst3r-small");
    default.is_dir().then_some(default)
}

const QUERIES: [usize; 3] = [1, 64, 1024];

fn bench(cr: &mut Criterion) {
    let Some(dir) = bundle_dir() else {
        let msg = "e2e bench SKIPPED: no model bundle. Set POINTST3R_BENCH_MODEL to a bundle \
                   folder (e.g. out/small_random, made by `cd models && .venv/bin/python -m \
                   pointst3r_net export --config small --out ../out/small_random --name \
                   pointst3r-small-random-fp32`) or put one at models/pointst3r-small. \
                   Nothing was measured.";
        println!("{msg}");
        eprintln!("{msg}");
        return;
    };
    let t0 = Instant::now();
    let bundle = Bundle::open(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    let net = Arc::new(Network::load(&bundle).unwrap_or_else(|e| panic!("{}: {e}", dir.display())));
    let m = bundle.manifest();
    let (w, h) = net.input_size();
    eprintln!(
        "e2e: bundle {} ({}, {w}x{h}, {}-d descriptors, {:.1} MB of weights) from {}; \
         first load {:.2} s; matcher {}; one thread throughout",
        m.name,
        m.precision,
        net.desc_dim(),
        bundle.weight_bytes() as f64 / 1e6,
        dir.display(),
        t0.elapsed().as_secs_f64(),
        pointst3r::matcher::Isa::detect().name()
    );

    let mut g = cr.benchmark_group("e2e/load");
    g.sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_millis(1))
        .measurement_time(Duration::from_secs(5));
    g.bench_function("open+load", |b| {
        b.iter(|| Network::load(&Bundle::open(&dir).unwrap()).unwrap())
    });
    g.finish();

    let frames = [frame(0, w, h), frame(1, w, h), frame(2, w, h)];
    let mut s = net.session().unwrap();
    let mut g = cr.benchmark_group("e2e");
    // Flat sampling: every sample runs the same number of iterations (criterion's advice for
    // runs of tens of milliseconds and more).
    g.sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    g.bench_function("encode/frame", |b| {
        b.iter(|| net.encode_in(&mut s, &frames[1]).unwrap())
    });
    let tokens = [
        net.encode_in(&mut s, &frames[0]).unwrap(),
        net.encode_in(&mut s, &frames[1]).unwrap(),
    ];
    g.bench_function("decode/pair", |b| {
        b.iter(|| net.decode_in(&mut s, &tokens[0], &tokens[1]).unwrap())
    });

    let one = TrackerOptions {
        threads: 1,
        ..TrackerOptions::default()
    };
    let out = net.decode_in(&mut s, &tokens[0], &tokens[1]).unwrap();
    for &n in &QUERIES {
        let queries: Vec<Query> = (0..n)
            .map(|i| Query {
                t: 0,
                x: ((i * 37) % w as usize) as f32 + 0.5,
                y: ((i * 11) % h as usize) as f32 + 0.5,
            })
            .collect();
        let mut pt = PointTracker::new(net.clone(), (w, h), &queries, one).unwrap();
        pt.push_frames(&frames[..2]).unwrap();
        // Everything after the decoder for one target frame: planar copies, sampling, the
        // top-1 matcher, visibility, bookkeeping.
        g.bench_with_input(BenchmarkId::new("match_pair", n), &n, |b, _| {
            b.iter(|| pt.match_pair(0, 1, &out, None).unwrap())
        });
        // One target frame once its tokens exist: decoder + match_pair.
        g.bench_with_input(BenchmarkId::new("target_frame", n), &n, |b, _| {
            b.iter(|| {
                let out = net.decode_in(&mut s, &tokens[0], &tokens[1]).unwrap();
                pt.match_pair(0, 1, &out, None).unwrap()
            })
        });
        // Streaming: a new frame arrives (encoder + decoder + match_pair), as
        // PointTracker::push_frame runs it. The tracker keeps every frame's tokens.
        let mut pt = PointTracker::new(net.clone(), (w, h), &queries, one).unwrap();
        pt.push_frame(&frames[0]).unwrap();
        g.bench_with_input(BenchmarkId::new("push_frame", n), &n, |b, _| {
            b.iter(|| pt.push_frame(&frames[2]).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
