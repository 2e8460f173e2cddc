//! `pointst3r info`: the CPU's features, the kernels chosen for a bundle, its precision per layer.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use pointst3r::Network;

use super::{cpu_name, open_model};

#[derive(Args)]
pub struct InfoArgs {
    /// Model bundle (default: the committed default model at --precision).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which committed variant of the default model (without --model).
    #[arg(long, value_parser = ["fp32", "fp16", "int8"], conflicts_with = "model")]
    precision: Option<String>,
    /// List every weighted layer with its precision.
    #[arg(long)]
    layers: bool,
    /// Roofline: measure this core's f32 FMA peak (registers only), then time the encoder
    /// and decoder (one thread, noise frames) and print each graph's GFLOP/s and its share
    /// of the peak.
    #[arg(long)]
    bench: bool,
    /// Timed runs per graph with --bench (the median is printed).
    #[arg(long, default_value_t = 20, requires = "bench")]
    runs: usize,
}

pub fn cmd_info(a: InfoArgs) -> Result<()> {
    use pointst3r::runtime::cpu::CpuFeatures;
    let cpu = CpuFeatures::detect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("CPU: {} ({cores} logical cores)", cpu_name());
    println!("features: {}", cpu.summary());
    println!(
        "int8 matmul kernels: tract's {}; ours ({}) {}",
        if cpu.int8_fast() {
            "fast here (VNNI / AMX / dot product)"
        } else {
            "slow here (no VNNI / AMX / dot product)"
        },
        pointst3r::runtime::kernels::i8gemm::I8Isa::detect().name(),
        if cpu.int8_ours() {
            "available"
        } else {
            "not available (no AVX2 / AVX-512BW)"
        }
    );
    println!(
        "f32 matmul and attention kernels: {}",
        match pointst3r::runtime::ops::matmul::our_f32_kernel() {
            Ok(isa) => format!(
                "ours ({}), attention {}",
                isa.name(),
                if std::env::var_os("POINTST3R_UNFUSED_ATTENTION").is_some_and(|v| v != "0") {
                    "unfused (POINTST3R_UNFUSED_ATTENTION is set)"
                } else {
                    "fused"
                }
            ),
            Err(why) => format!("tract's ({why})"),
        }
    );
    let v = pointst3r::ViterbiParams::default();
    println!(
        "decoders: viterbi (the default of track and eval: a path through each query's {} best \
         local maxima per frame, motion sigma {} px / cap {} px at 256 wide, temperature {}, \
         steps across frames called occluded charged {} of the motion cost, the query's own \
         position among the candidates: {} (--viterbi-stay); offline, or \
         streaming with --lag L: each frame final L frames after it arrives; track takes lag {} \
         when the offline candidates would pass {} GiB); argmax (--decode argmax: each frame's \
         cosine argmax on its own, the paper's; --protocol pointst3r always)",
        v.k,
        v.sigma,
        v.cap,
        v.temperature,
        v.occluded_motion,
        if v.stay { "yes" } else { "no" },
        super::AUTO_LAG,
        super::OFFLINE_CANDIDATE_BUDGET >> 30
    );
    let bundle = open_model(a.model.as_deref(), a.precision.as_deref())?;
    let dir = bundle.dir().to_path_buf();
    let m = bundle.manifest();
    let bytes: u64 = m.files.values().map(|f| f.bytes).sum();
    println!(
        "\nbundle: {} ({}), precision {}, {:.1} MB {}, input {}x{}",
        m.name,
        dir.display(),
        m.precision,
        bytes as f64 / 1e6,
        if bundle.embedded().is_some() {
            "compiled into the executable"
        } else {
            "on disk"
        },
        m.input.width,
        m.input.height
    );
    let json: serde_json::Value = serde_json::from_slice(&bundle.manifest_bytes()?)?;
    let layers = &json["quantization"]["layers"];
    let net = Network::load_with(
        &bundle,
        pointst3r::runtime::LoadOptions {
            pointmap: m.graphs.contains_key("pointmap"),
            ..Default::default()
        },
    )
    .with_context(|| format!("loading {}", dir.display()))?;
    for (graph, kernels) in net.kernels() {
        let mut counts = std::collections::BTreeMap::<String, usize>::new();
        match layers[graph].as_array() {
            Some(list) => {
                for l in list {
                    *counts
                        .entry(l["precision"].as_str().unwrap_or("?").to_string())
                        .or_default() += 1;
                }
            }
            None => {
                counts.insert(m.precision.clone(), 0);
            }
        }
        let counts: Vec<String> = counts
            .iter()
            .map(|(p, n)| {
                if *n > 0 {
                    format!("{n} {p}")
                } else {
                    format!("all {p}")
                }
            })
            .collect();
        let kernels: Vec<String> = kernels.iter().map(|(k, n)| format!("{k} x{n}")).collect();
        println!(
            "  {graph}: layers {}; kernels: {}",
            counts.join(", "),
            kernels.join(", ")
        );
        if a.layers {
            if let Some(list) = layers[graph].as_array() {
                for l in list {
                    println!(
                        "    {:<14} {:<14} {:?} {}",
                        l["precision"].as_str().unwrap_or("?"),
                        l["op"].as_str().unwrap_or("?"),
                        l["weight_shape"],
                        l["node"].as_str().unwrap_or("?")
                    );
                }
            }
        }
    }
    let choices = pointst3r::runtime::ops::int8linear::int8_choices();
    if !choices.is_empty() {
        let mut counts = std::collections::BTreeMap::<String, usize>::new();
        for c in &choices {
            *counts.entry(c.kernel.name()).or_default() += 1;
        }
        let counts: Vec<String> = counts.iter().map(|(k, n)| format!("{k} x{n}")).collect();
        println!(
            "\nint8 layers, kernel chosen at load (fastest measured of ours, tract's int8, f32 on \
             dequantised weights; POINTST3R_INT8_KERNEL forces one): {}",
            counts.join(", ")
        );
        let mut shown = std::collections::HashSet::new();
        for c in &choices {
            // One line per distinct shape (layers of one shape share the measurement), or
            // every layer with --layers.
            if a.layers || shown.insert((c.m, c.k, c.n)) {
                println!(
                    "  {:>4} x {:>4} x {:>4}  {:<16} {}{}",
                    c.m,
                    c.k,
                    c.n,
                    c.kernel.name(),
                    c.why,
                    if a.layers {
                        format!("  [{}]", c.layer)
                    } else {
                        String::new()
                    }
                );
            }
        }
    }
    if let Some(w) = cpu.warning_for(&m.precision) {
        println!("\n{w}");
    }
    if a.bench {
        roofline(&net, a.runs.max(1))?;
    }
    Ok(())
}

/// The `--bench` section: FMA peak, then per graph median ms, GFLOP/s and share of the peak.
fn roofline(net: &Network, runs: usize) -> Result<()> {
    use pointst3r::runtime::kernels::{peak, sgemm::Isa};
    use std::time::{Duration, Instant};
    let isa = Isa::detect();
    let peak = peak::fma_peak_gflops(isa, 5, Duration::from_millis(200));
    println!(
        "\nroofline (one thread): f32 FMA peak {peak:.1} GFLOP/s ({} registers only, best of 5)",
        isa.name()
    );
    let (w, h) = net.input_size();
    let frame = |seed: u32| {
        image::RgbImage::from_fn(w, h, |x, y| {
            let v = (x.wrapping_mul(73) ^ y.wrapping_mul(151) ^ seed.wrapping_mul(97)) as u8;
            image::Rgb([v, v.wrapping_mul(3), v.wrapping_add(91)])
        })
    };
    let mut session = net.session()?;
    let (f1, f2) = (frame(1), frame(2));
    let t1 = net.encode_in(&mut session, &f1)?;
    let t2 = net.encode_in(&mut session, &f2)?;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // Median seconds of `runs` runs after two warm-up runs.
    let mut timed = |graph: &str| -> Result<f64> {
        let mut v = Vec::with_capacity(runs + 2);
        for _ in 0..runs + 2 {
            let t = Instant::now();
            if graph == "encoder" {
                std::hint::black_box(net.encode_in(&mut session, &f1)?);
            } else {
                std::hint::black_box(net.decode_in(&mut session, &t1, &t2)?);
            }
            v.push(t.elapsed().as_secs_f64());
        }
        Ok(median(v[2..].to_vec()))
    };
    let mut times = std::collections::BTreeMap::new();
    for graph in ["encoder", "decoder"] {
        times.insert(graph, timed(graph)?);
    }
    for (graph, flops) in net.flops() {
        let Some(&s) = times.get(graph) else {
            continue;
        };
        let g = flops / s / 1e9;
        println!(
            "  {graph}: {:.2} GFLOP per run, median {:.1} ms of {runs}: {g:.1} GFLOP/s, {:.0} % of peak",
            flops / 1e9,
            s * 1e3,
            100.0 * g / peak
        );
    }
    Ok(())
}
