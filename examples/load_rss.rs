//! Load time and memory of a bundle: RSS (resident) and its peak (VmHWM, from
//! /proc/self/status) after each stage, against the bundle's weight bytes.
//!
//!   cargo run --release --example load_rss -- [BUNDLE] [--3d]

use std::time::Instant;

use pointst3r::{Bundle, LoadOptions, Network};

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

fn report(stage: &str, weights: u64) {
    let (rss, hwm) = (status_kib("VmRSS:"), status_kib("VmHWM:"));
    let w = weights as f64 / 1024.0;
    println!(
        "{stage:<28} RSS {:>7.1} MiB ({:.2}x weights)   peak {:>7.1} MiB ({:.2}x)",
        rss as f64 / 1024.0,
        rss as f64 / w,
        hwm as f64 / 1024.0,
        hwm as f64 / w
    );
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let three_d = args.iter().any(|a| a == "--3d");
    let dir = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .cloned()
        .unwrap_or_else(|| "models/pointst3r-small".into());
    let t0 = Instant::now();
    let bundle = Bundle::open(&dir)?;
    let opened = t0.elapsed();
    let m = bundle.manifest();
    let mut weights = 0;
    for (name, g) in &m.graphs {
        if name == "pointmap" && !three_d {
            continue;
        }
        if let Some(f) = g.data.as_ref().and_then(|d| m.files.get(d)) {
            weights += f.bytes;
        }
    }
    println!(
        "bundle {dir}: {:.1} MiB of weights loaded ({})",
        weights as f64 / 1048576.0,
        if three_d {
            "encoder, decoder, pointmap"
        } else {
            "encoder, decoder"
        }
    );
    report("start (bundle checked)", weights);
    let t1 = Instant::now();
    let net = Network::load_with(
        &bundle,
        LoadOptions {
            pointmap: three_d,
            ..Default::default()
        },
    )?;
    let loaded = t1.elapsed();
    report("loaded + optimised", weights);
    let (w, h) = net.input_size();
    let frame = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 128]));
    let mut s = net.session()?;
    let t2 = Instant::now();
    let a = net.encode_in(&mut s, &frame)?;
    let b = net.encode_in(&mut s, &frame)?;
    let out = net.decode_in(&mut s, &a, &b)?;
    if three_d {
        net.pointmap_in(&mut s, &a, &b, &out)?;
    }
    let first = t2.elapsed();
    drop(out);
    report("after a first pair", weights);
    for _ in 0..5 {
        let out = net.decode_in(&mut s, &a, &b)?;
        if three_d {
            net.pointmap_in(&mut s, &a, &b, &out)?;
        }
    }
    report("steady (after 6 pairs)", weights);
    println!(
        "checksums + manifest {:.3} s, load + optimise {:.3} s, first pair {:.3} s",
        opened.as_secs_f64(),
        loaded.as_secs_f64(),
        first.as_secs_f64()
    );
    Ok(())
}
