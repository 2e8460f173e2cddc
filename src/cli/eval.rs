//! `pointst3r eval`: a tracker, or its predictions, scored on a dataset.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::data::{self};
use pointst3r::eval::{self, MergedPredictions, PredictionWriter, StaticTracker, Tracker};
use pointst3r::io::{self};
use pointst3r::metrics::QueryMode;
use pointst3r::{ModelTracker, TrackerOptions};

use super::{bar, check_output, open_model, warn_if_slow, DatasetArgs, DecodeArgs};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    Tapnet,
    Pointst3r,
}

/// `eval --lift`: where a 2D tracker's 3D positions come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Lift {
    /// The ground truth's depth of the true point, its intrinsics and cameras (an upper bound).
    GtDepth,
    /// Our network's pointmap of each (query frame, frame) pair at the tracked point.
    Pointmap,
}

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    dataset: DatasetArgs,
    /// How queries are sampled from the ground truth (tapnet's modes).
    #[arg(long, value_enum, default_value = "first")]
    query_mode: QueryMode,
    /// Evaluation protocol: `tapnet` (tapnet's conventions and metrics: AJ, delta_avg, OA) or
    /// `pointst3r` (the paper's scripts: (W-1) scaling, no half-pixel shift, d_avg and
    /// vis_acc; with a model only, queries at each track's first visible frame).
    #[arg(long, value_enum, default_value = "tapnet")]
    protocol: Protocol,
    /// A built-in tracker: `static` predicts the query position, visible, in every frame.
    #[arg(long, value_parser = ["static"], conflicts_with = "predictions")]
    tracker: Option<String>,
    /// Track with a model bundle (a folder with model.json) on the Rust runtime; with no
    /// tracker option at all, the committed models/pointst3r-small. With --tracker or
    /// --predictions, the model whose pointmap --lift pointmap uses.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which committed variant of the default model to track with (without --model).
    #[arg(long, value_parser = ["fp32", "fp16", "int8"], conflicts_with_all = ["model", "predictions", "tracker"])]
    precision: Option<String>,
    /// Sub-pixel refinement of each match (with --model).
    #[arg(long)]
    refine: bool,
    #[command(flatten)]
    decode: DecodeArgs,
    /// Pairs in flight at once (with --model; default: the number of cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Score a tracker's predictions (an .npz in the layout of the README); several files
    /// (e.g. one per shard) are merged: together they must hold every video exactly once.
    #[arg(long, num_args = 1..)]
    predictions: Vec<PathBuf>,
    /// Evaluate only shard K of N (videos K, K+N, K+2N, ...; K from 0), for N independent
    /// jobs: each writes its --write-predictions file, and `eval --predictions` on all of them
    /// scores the whole dataset.
    #[arg(long)]
    shard: Option<pointst3r::eval::Shard>,
    /// Also score 3D tracks against the dataset's 3D ground truth (TAP-Vid-3D clips, the synth
    /// preset), in each query frame's camera, under tapnet's TAP-Vid-3D protocol (3D-AJ, APD,
    /// OA) and the paper's (median scaling, APD at 0.1 / 0.3 / 0.5 / 1.0 m). A model tracks
    /// with its pointmap graph; other trackers need --lift.
    #[arg(long = "3d")]
    three_d: bool,
    /// tapnet's scaling of predicted 3D tracks (with --3d; the paper's protocol always uses the
    /// median).
    #[arg(long, value_enum, default_value = "median", requires = "three_d")]
    scaling: pointst3r::metrics::tapvid3d::Scaling,
    /// Lift 2D tracks to 3D (with --3d): `gt-depth` with the ground truth's depth, intrinsics
    /// and cameras (an upper-bound reference), `pointmap` with the model's pointmap (the
    /// committed model unless --model).
    #[arg(long, value_enum, requires = "three_d")]
    lift: Option<Lift>,
    /// Write the metrics as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write what the tracker predicted (same .npz layout as --predictions).
    #[arg(long)]
    write_predictions: Option<PathBuf>,
    /// Replace output files that already exist.
    #[arg(long)]
    force: bool,
}

pub fn cmd_eval(a: EvalArgs) -> Result<()> {
    let ds_path = a.dataset.dataset.as_path();
    let mut inputs = vec![ds_path];
    inputs.extend(a.predictions.iter().map(PathBuf::as_path));
    for out in [&a.json, &a.write_predictions].into_iter().flatten() {
        check_output(out, a.force, &inputs)?;
    }
    if a.shard.is_some() && a.write_predictions.is_none() && a.predictions.is_empty() {
        bail!(
            "--shard evaluates part of the dataset: give --write-predictions FILE so that \
             `eval --predictions` can merge the shards' files"
        );
    }
    if a.model.is_some()
        && (a.tracker.is_some() || !a.predictions.is_empty())
        && a.lift != Some(Lift::Pointmap)
    {
        bail!(
            "--model tracks, --tracker / --predictions give the tracks: give one of them (with \
             --3d --lift pointmap, --model names the model whose pointmap lifts them)"
        );
    }
    let ds = data::open(ds_path, a.dataset.format)
        .with_context(|| format!("opening dataset {}", ds_path.display()))?;
    let mp = indicatif::MultiProgress::new();
    if a.protocol == Protocol::Pointst3r && !a.three_d {
        return eval_pointst3r(&a, ds.as_ref(), &mp);
    }
    if a.protocol == Protocol::Pointst3r {
        eprintln!(
            "note: --3d prints the paper's 3D protocol beside tapnet's in one run; its 2D table \
             is tapnet's (the paper's 2D protocol runs without --3d)"
        );
    }
    let three_d = if a.three_d {
        Some(options_3d(&a)?)
    } else {
        None
    };
    let shard = a.shard.unwrap_or(eval::Shard::ALL);
    let mut tracker: Box<dyn Tracker> = match (&a.tracker, a.predictions.is_empty()) {
        (None, true) => Box::new(eval_model_tracker(&a, &mp)?),
        (_, false) => Box::new(MergedPredictions::open_covering(
            &a.predictions,
            ds.as_ref(),
            shard,
        )?),
        (Some(t), true) if t == "static" => Box::new(StaticTracker),
        _ => bail!("give --tracker static or --predictions FILE"),
    };
    let mut writer = a
        .write_predictions
        .as_deref()
        .map(PredictionWriter::create)
        .transpose()?;
    let pb = mp.add(bar(shard.videos(ds.len()).len() as u64, "eval"));
    let report = eval::evaluate_with(
        ds.as_ref(),
        tracker.as_mut(),
        a.query_mode,
        shard,
        three_d.as_ref(),
        writer.as_mut(),
        &mut |name| {
            pb.set_message(name.to_string());
            pb.inc(1);
        },
    )?;
    pb.finish_and_clear();
    if let Some(w) = writer {
        w.finish()?;
    }
    print!("{}", report.table());
    if let Some(j) = &a.json {
        io::write_atomic(j, report.to_json().as_bytes())
            .with_context(|| format!("writing {}", j.display()))?;
    }
    Ok(())
}

/// The model tracker `eval` runs (with a spinner counting decoded pairs).
fn eval_model_tracker(a: &EvalArgs, mp: &indicatif::MultiProgress) -> Result<ModelTracker> {
    let bundle = open_model(a.model.as_deref(), a.precision.as_deref())?;
    let dir = bundle.dir().to_path_buf();
    warn_if_slow(&bundle);
    // The paper's protocol decodes with its argmax (with --3d too).
    let (decode, lag) = if a.protocol == Protocol::Pointst3r {
        if a.decode.decode == Some(super::DecodeKind::Viterbi) || a.decode.lag.is_some() {
            bail!("--protocol pointst3r decodes with the paper's argmax: drop --decode / --lag");
        }
        (pointst3r::Decode::Argmax, None)
    } else {
        (a.decode.decode()?, a.decode.lag()?)
    };
    eprintln!(
        "decoding: {}",
        match (&decode, lag) {
            (pointst3r::Decode::Argmax, _) => "argmax (each frame on its own)".to_string(),
            (pointst3r::Decode::Viterbi(p), None) => format!("viterbi, offline (k {})", p.k),
            (pointst3r::Decode::Viterbi(p), Some(l)) => format!("viterbi, lag {l} (k {})", p.k),
        }
    );
    let mut opts = TrackerOptions {
        refine: a.refine,
        decode,
        lag,
        // The model's own 3D positions, unless they are lifted from its 2D tracks.
        three_d: a.three_d && a.lift.is_none(),
        ..TrackerOptions::default()
    };
    if let Some(n) = a.threads {
        opts.threads = n.max(1);
    }
    let mut t = ModelTracker::load(&bundle, opts)
        .with_context(|| format!("loading model bundle {}", dir.display()))?;
    let pairs = mp.add(ProgressBar::new_spinner());
    pairs.set_style(
        ProgressStyle::with_template("{spinner} {pos} frame pairs decoded ({per_sec})")
            .expect("valid template"),
    );
    let p = pairs.clone();
    t.on_pair(move || p.inc(1));
    eprintln!("tracking with {}", dir.display());
    Ok(t)
}

/// What `eval --3d` scores with: the scaling and where 3D positions come from (for
/// `--lift pointmap`, the network loaded with its pointmap graph).
fn options_3d(a: &EvalArgs) -> Result<eval::three_d::Options3d> {
    use eval::three_d::{Lifting, Options3d};
    let lifting = match a.lift {
        None => {
            if a.tracker.is_some() {
                bail!(
                    "--tracker static has no 3D output: add --lift gt-depth (the ground truth's \
                     depth, an upper bound) or --lift pointmap (the model's pointmap)"
                );
            }
            Lifting::Tracker
        }
        Some(Lift::GtDepth) => Lifting::GroundTruthDepth,
        Some(Lift::Pointmap) => {
            let bundle = open_model(a.model.as_deref(), a.precision.as_deref())?;
            let dir = bundle.dir().to_path_buf();
            let net = pointst3r::Network::load_with(
                &bundle,
                pointst3r::LoadOptions {
                    pointmap: true,
                    ..Default::default()
                },
            )
            .with_context(|| format!("loading the pointmap graph of {}", dir.display()))?;
            eprintln!("lifting 2D tracks with the pointmap of {}", dir.display());
            Lifting::Pointmap(std::sync::Arc::new(net))
        }
    };
    Ok(Options3d {
        scaling: a.scaling,
        lifting,
    })
}

/// `eval --protocol pointst3r`: the paper's scripts (pointst3r::eval::pointst3r).
fn eval_pointst3r(
    a: &EvalArgs,
    ds: &dyn data::Dataset,
    mp: &indicatif::MultiProgress,
) -> Result<()> {
    if a.shard.is_some() {
        bail!(
            "--shard merges tapnet-protocol predictions files; --protocol pointst3r scores \
             the whole dataset in one run"
        );
    }
    if a.tracker.is_some() || !a.predictions.is_empty() {
        bail!(
            "--protocol pointst3r tracks with a model (its coordinates are the network's pixels): \
             drop --tracker / --predictions, or use --protocol tapnet"
        );
    }
    if a.query_mode != QueryMode::First {
        bail!(
            "--protocol pointst3r queries each track at its first visible frame: drop --query-mode"
        );
    }
    if a.write_predictions.is_some() {
        bail!(
            "--write-predictions holds tapnet-protocol queries; with --protocol pointst3r use --json"
        );
    }
    if a.refine {
        bail!("--protocol pointst3r takes the argmax pixel, as the paper: drop --refine");
    }
    let mut tracker = eval_model_tracker(a, mp)?;
    let pb = mp.add(bar(ds.len() as u64, "eval"));
    let report = eval::pointst3r::evaluate(ds, &mut tracker, &mut |name| {
        pb.set_message(name.to_string());
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    print!("{}", report.table());
    if let Some(j) = &a.json {
        io::write_atomic(j, report.to_json().as_bytes())
            .with_context(|| format!("writing {}", j.display()))?;
    }
    Ok(())
}
