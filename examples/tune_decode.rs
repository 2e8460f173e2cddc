//! Scores several decodings of the same matcher output on a dataset in one run: the network and
//! the matcher run once per video (the Viterbi decoder keeps every frame's candidates), then the
//! argmax and the Viterbi decoder at each parameter set are scored with `pointst3r eval`'s
//! metrics (tapnet "first" queries). For choosing the Viterbi parameters on training videos,
//! and for measuring the chosen ones on val at the price of one tracking run.
//!
//! ```text
//! cargo run --release --example tune_decode -- DATASET MODEL OUT_DIR [K,SIGMA,CAP,TEMP[,LAG][,occ=O][,stay=1] ...]
//! ```
//!
//! A fifth value (or `lag=L`) scores the streaming decoder with that fixed lag (`track
//! --lag`), simulated over the same candidates frame by frame
//! (`PointTracker::tracks_decoded_lag`); `occ=O` charges steps across frames the visibility
//! head calls occluded O times the motion cost (without it: 0, free, the 2026-12-17
//! decoding); `stay=1` keeps the query's own position among the candidates (`track
//! --viterbi-stay true`; the sets with it track once more). `TUNE_REFINE=1` tracks with sub-pixel refinement (`track --refine`).
//!
//! Writes `OUT_DIR/decode_<i>.npz` (the predictions, `pointst3r eval --predictions` layout)
//! and prints one row per decoding: delta_avg, AJ, OA, < 1 / < 2 px, and the dynamic /
//! static splits where the dataset labels them (x100).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use pointst3r::data::{self, Format, Video};
use pointst3r::eval::{self, Prediction, PredictionWriter, Shard, Tracker};
use pointst3r::metrics::{Metrics, QueryMode, QuerySet};
use pointst3r::{Bundle, Decode, Network, PointTracker, Query, TrackerOptions, ViterbiParams};

struct Multi {
    net: Arc<Network>,
    decodes: Vec<(Decode, Option<usize>)>,
    writers: Vec<PredictionWriter>,
    kmax: usize,
    refine: bool,
}

impl Tracker for Multi {
    fn name(&self) -> String {
        "tune_decode".into()
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> pointst3r::Result<Prediction> {
        let source = Path::new(&video.name);
        let frames = (0..video.num_frames())
            .map(|t| video.frames.get(t, source))
            .collect::<pointst3r::Result<Vec<_>>>()?;
        let q: Vec<Query> = queries
            .query_points
            .outer_iter()
            .map(|r| Query {
                t: r[0].round_ties_even().max(0.0) as usize,
                x: r[2],
                y: r[1],
            })
            .collect();
        // The candidates differ with `stay` (the query's own position among them), so one
        // tracking run per value the sets use; the argmax (slot 0, the same either way) decodes
        // from the first of them.
        let stays = |d: &Decode| matches!(d, Decode::Viterbi(p) if p.stay);
        let plain_sets = self.decodes[1..].iter().any(|d| !stays(&d.0));
        let argmax_with = !plain_sets && self.decodes.len() > 1;
        let mut first = None;
        for stay in [false, true] {
            let ours: Vec<usize> = (0..self.decodes.len())
                .filter(|&i| {
                    if i == 0 {
                        stay == argmax_with
                    } else {
                        stays(&self.decodes[i].0) == stay
                    }
                })
                .collect();
            if ours.is_empty() {
                continue;
            }
            let opts = TrackerOptions {
                decode: Decode::Viterbi(ViterbiParams {
                    k: self.kmax,
                    stay,
                    ..Default::default()
                }),
                frames_hint: frames.len(),
                refine: self.refine,
                ..TrackerOptions::default()
            };
            let size = frames[0].dimensions();
            let mut pt = PointTracker::new(self.net.clone(), size, &q, opts)?;
            pt.push_frames(&frames)?;
            for i in ours {
                let pred = match &self.decodes[i] {
                    (Decode::Viterbi(p), Some(lag)) => pt.tracks_decoded_lag(p, *lag)?,
                    (d, _) => pt.tracks_decoded(d)?,
                }
                .to_prediction();
                self.writers[i].add(video, queries, &pred)?;
                if i == 0 {
                    first = Some(pred);
                }
            }
        }
        Ok(first.expect("the argmax decodes from the first run"))
    }
}

fn row(name: &str, m: &Metrics, dynamic: Option<&Metrics>, stat: Option<&Metrics>) -> String {
    let g = |m: &Metrics, k: &str| m.get(k).map_or(f64::NAN, |v| 100.0 * v);
    let d = |m: Option<&Metrics>| m.map_or(f64::NAN, |m| g(m, "average_pts_within_thresh"));
    format!(
        "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
        g(m, "average_pts_within_thresh"),
        g(m, "average_jaccard"),
        g(m, "occlusion_accuracy"),
        g(m, "pts_within_1"),
        g(m, "pts_within_2"),
        d(dynamic),
        d(stat),
    )
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        anyhow::bail!(
            "usage: tune_decode DATASET MODEL OUT_DIR [K,SIGMA,CAP,TEMP[,LAG][,occ=O][,stay=1] ...]"
        );
    }
    let (dataset, model, out) = (
        PathBuf::from(&args[0]),
        PathBuf::from(&args[1]),
        PathBuf::from(&args[2]),
    );
    let mut decodes = vec![(Decode::Argmax, None)];
    let sets: Vec<&str> = if args.len() > 3 {
        args[3..].iter().map(|s| s.as_str()).collect()
    } else {
        vec!["48,3,40,0.03,occ=1"]
    };
    for s in sets {
        // K,SIGMA,CAP,TEMP then, optionally, LAG and/or occ=O (the occluded steps' share of
        // the motion cost).
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let num = |x: &str| {
            x.parse::<f32>()
                .map_err(|e| anyhow::anyhow!("{s}: {x}: {e}"))
        };
        anyhow::ensure!(
            parts.len() >= 4,
            "{s}: expected K,SIGMA,CAP,TEMP[,LAG][,occ=O]"
        );
        let mut p = ViterbiParams {
            k: num(parts[0])? as usize,
            sigma: num(parts[1])?,
            cap: num(parts[2])?,
            temperature: num(parts[3])?,
            occluded_motion: 0.0,
            stay: false,
        };
        let mut lag = None;
        for x in &parts[4..] {
            match x.split_once('=') {
                None => lag = Some(num(x)? as usize),
                Some(("lag", v)) => lag = Some(num(v)? as usize),
                Some(("occ", v)) => p.occluded_motion = num(v)?,
                Some(("stay", v)) => p.stay = num(v)? != 0.0,
                Some((key, _)) => anyhow::bail!("{s}: unknown value {key}"),
            }
        }
        p.validate().map_err(anyhow::Error::msg)?;
        decodes.push((Decode::Viterbi(p), lag));
    }
    let kmax = decodes.iter().map(|d| d.0.candidates()).max().unwrap_or(1);
    std::fs::create_dir_all(&out)?;
    let paths: Vec<PathBuf> = (0..decodes.len())
        .map(|i| out.join(format!("decode_{i}.npz")))
        .collect();
    let writers = paths
        .iter()
        .map(|p| PredictionWriter::create(p))
        .collect::<pointst3r::Result<Vec<_>>>()?;
    let net = Arc::new(Network::load(&Bundle::open(&model)?)?);
    let ds = data::open(&dataset, Format::Auto)?;
    let start = std::time::Instant::now();
    let mut multi = Multi {
        net,
        decodes: decodes.clone(),
        writers,
        kmax,
        // TUNE_REFINE=1: candidates refined to sub-pixel positions (`track --refine`).
        refine: std::env::var("TUNE_REFINE").is_ok_and(|v| v == "1"),
    };
    eval::evaluate(&*ds, &mut multi, QueryMode::First, None, &mut |name| {
        eprintln!("{name} done at {:.0} s", start.elapsed().as_secs_f64())
    })?;
    for w in multi.writers {
        w.finish()?;
    }
    println!("cpu: {}", pointst3r::runtime::cpu::cpu_name());
    println!("| decoding | delta_avg | AJ | OA | < 1 px | < 2 px | dynamic delta_avg | static delta_avg |");
    println!("|---|---|---|---|---|---|---|---|");
    for (d, p) in decodes.iter().zip(&paths) {
        let r = eval::score_predictions(
            &*ds,
            std::slice::from_ref(p),
            QueryMode::First,
            Shard::ALL,
            &mut |_| {},
        )?;
        let name = match d {
            (Decode::Argmax, _) => "argmax".to_string(),
            (Decode::Viterbi(p), lag) => format!(
                "viterbi k {} sigma {} cap {} temp {}{}{}{}",
                p.k,
                p.sigma,
                p.cap,
                p.temperature,
                if p.occluded_motion > 0.0 {
                    format!(", occluded motion {}", p.occluded_motion)
                } else {
                    String::new()
                },
                lag.map_or(String::new(), |l| format!(", lag {l}")),
                if p.stay { ", stay" } else { "" }
            ),
        };
        println!(
            "{}",
            row(&name, &r.mean, r.dynamic.as_ref(), r.static_.as_ref())
        );
    }
    Ok(())
}
