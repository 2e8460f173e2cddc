//! `pointst3r eval`: a tracker, or its predictions, scored on a dataset.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::data::{self};
use pointst3r::eval::{self, MergedPredictions, PredictionWriter, StaticTracker, Tracker};
use pointst3r::io::{self};
use pointst3r::metrics::QueryMode;
use pointst3r::{Bundle, ModelTracker, TrackerOptions};

use super::{bar, check_output, default_model, warn_if_slow, DatasetArgs, DecodeArgs};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    Tapnet,
    Pointst3r,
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
    #[arg(long, value_parser = ["static"], conflicts_with_all = ["predictions", "model"])]
    tracker: Option<String>,
    /// Track with a model bundle (a folder with model.json) on the Rust runtime; with no
    /// tracker option at all, the committed models/pointst3r-small.
    #[arg(long, conflicts_with = "predictions")]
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
    let ds = data::open(ds_path, a.dataset.format)
        .with_context(|| format!("opening dataset {}", ds_path.display()))?;
    let mp = indicatif::MultiProgress::new();
    if a.protocol == Protocol::Pointst3r {
        return eval_pointst3r(&a, ds.as_ref(), &mp);
    }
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
    let report = eval::evaluate_shard(
        ds.as_ref(),
        tracker.as_mut(),
        a.query_mode,
        shard,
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
    let dir = match &a.model {
        Some(d) => d.clone(),
        None => default_model(a.precision.as_deref())?,
    };
    let bundle =
        Bundle::open(&dir).with_context(|| format!("opening model bundle {}", dir.display()))?;
    warn_if_slow(&bundle);
    let mut opts = TrackerOptions {
        refine: a.refine,
        decode: a.decode.decode()?,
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
    if a.decode.decode != super::DecodeKind::Argmax {
        bail!("--protocol pointst3r decodes with the paper's argmax: drop --decode");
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
