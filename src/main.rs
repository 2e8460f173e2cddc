//! The `pointst3r` command line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::data::{self, Format};
use pointst3r::eval::{self, MergedPredictions, PredictionWriter, StaticTracker, Tracker};
use pointst3r::frames::FrameSource;
use pointst3r::metrics::QueryMode;
use pointst3r::runtime::{Bundle, ModelTracker, Network, PointTracker, TrackerOptions};
use pointst3r::track_io;
use pointst3r::{synth, viz};

#[derive(Parser)]
#[command(
    name = "pointst3r",
    version,
    about = "Track any point through a video with PointSt3R on a small CPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate synthetic dynamic scenes with exact ground truth (our benchmark and training data).
    Synth(SynthArgs),
    /// Score a tracker, or a tracker's predictions, on a dataset with the TAP-Vid metrics.
    Eval(EvalArgs),
    /// Draw a dataset's ground-truth tracks over its frames (animated GIF or PNG strip).
    Show(ShowArgs),
    /// Track points through a video (a folder of frames or a video file) with a model bundle.
    Track(TrackArgs),
    /// Write an fp16 / int8 / int8-weights variant of an fp32 model bundle.
    Quantize(QuantizeArgs),
    /// The CPU's features, the kernels tract chose for a bundle and its precision per layer.
    Info(InfoArgs),
    /// Bundles side by side on a dataset: bytes, peak RSS, load time, ms per frame, scores and
    /// fidelity to the fp32 bundle, as markdown, JSON and an accuracy-vs-latency SVG.
    Report(ReportArgs),
    /// One bundle of `report`, in its own process (for its own peak RSS).
    #[command(hide = true)]
    ReportWorker(ReportWorkerArgs),
}

#[derive(Args)]
struct ReportArgs {
    /// Dataset to score on.
    #[arg(long)]
    dataset: PathBuf,
    /// Model bundles, comma-separated; the first fp32 one is the fidelity reference.
    #[arg(long, value_delimiter = ',', required = true)]
    models: Vec<PathBuf>,
    /// Output folder (report.md, report.json, report.svg, and the predictions under work/).
    #[arg(long, default_value = "report")]
    out: PathBuf,
    /// Pairs in flight while scoring (default: the number of cores); latency is always timed
    /// on one thread.
    #[arg(long)]
    threads: Option<usize>,
    /// Frames of the first video streamed for the latency (the first is not timed).
    #[arg(long, default_value_t = pointst3r::report::LATENCY_FRAMES)]
    latency_frames: usize,
    /// Replace an earlier report in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args)]
struct ReportWorkerArgs {
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long)]
    model: PathBuf,
    #[arg(long)]
    predictions: PathBuf,
    #[arg(long)]
    json: PathBuf,
    #[arg(long, default_value_t = 1)]
    threads: usize,
    #[arg(long, default_value_t = pointst3r::report::LATENCY_FRAMES)]
    latency_frames: usize,
}

#[derive(Args)]
struct InfoArgs {
    /// Model bundle (default: the committed default model at --precision).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which committed variant of the default model (without --model).
    #[arg(long, value_parser = ["fp32", "fp16", "int8"], conflicts_with = "model")]
    precision: Option<String>,
    /// List every weighted layer with its precision.
    #[arg(long)]
    layers: bool,
}

#[derive(Args)]
struct QuantizeArgs {
    /// The fp32 model bundle to start from.
    #[arg(long)]
    model: PathBuf,
    /// Target precision: fp16 (f16 storage), int8 (int8 matmuls), int8-weights (int8
    /// storage, f32 compute).
    #[arg(long, value_parser = ["fp16", "int8", "int8-weights"])]
    to: String,
    /// Layers kept in f32: node names containing any of these (comma-separated).
    #[arg(long, value_delimiter = ',')]
    keep_float: Vec<String>,
    /// int8 activation scales per tensor instead of per token.
    #[arg(long)]
    per_tensor: bool,
    /// Calibrate on real frame pairs of this dataset (best a few videos, e.g. two): per-layer
    /// int8 sensitivity (descriptor cosine with fp32), recorded in model.json and the card.
    #[arg(long)]
    calibrate: Option<PathBuf>,
    /// Frame pairs drawn from the calibration dataset.
    #[arg(long, default_value_t = 4, requires = "calibrate")]
    calib_pairs: usize,
    /// Mixed precision: keep the most sensitive layers in float until delta_avg (x100, on the
    /// calibration dataset) is within this of the fp32 bundle's (needs --calibrate, --to int8).
    #[arg(long, requires = "calibrate")]
    budget: Option<f64>,
    /// Name of the new bundle (default: the source's with the precision as suffix).
    #[arg(long)]
    name: Option<String>,
    /// The new bundle's folder (must not exist, or be empty).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct TrackArgs {
    /// Model bundle (a folder with model.json); default: the committed models/pointst3r-small.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Which committed variant of the default model (without --model): fp32, fp16 or int8.
    #[arg(long, value_parser = ["fp32", "fp16", "int8"], conflicts_with = "model")]
    precision: Option<String>,
    /// A folder of JPEG/PNG frames (name order) or a video file (decoded by ffmpeg).
    #[arg(long)]
    frames: PathBuf,
    /// Queries: a CSV of `t,x,y` rows, raster pixels of the original frames.
    #[arg(long, conflicts_with = "grid", required_unless_present = "grid")]
    queries: Option<PathBuf>,
    /// Queries: an N x N grid over frame --grid-frame.
    #[arg(long)]
    grid: Option<usize>,
    /// The frame the --grid queries start in.
    #[arg(long, default_value_t = 0, requires = "grid")]
    grid_frame: usize,
    /// Tracks output: .csv, .json or .npz (layouts in the README).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overlay picture: an animated .gif, a .png strip of 6 frames, or a folder (no extension)
    /// to fill with one PNG per frame.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Also output each point's 3D position in the query frame's camera (runs the pointmap graph).
    #[arg(long = "3d")]
    three_d: bool,
    /// Sub-pixel refinement of each match (off in the paper's procedure).
    #[arg(long)]
    refine: bool,
    /// Pairs in flight at once (default: the number of cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Trail length in the overlay, in frames.
    #[arg(long, default_value_t = 8)]
    trail: usize,
    /// Frames per second of the overlay GIF.
    #[arg(long, default_value_t = 10)]
    fps: u32,
    /// Replace output files that already exist.
    #[arg(long)]
    force: bool,
}

#[derive(Args)]
struct SynthArgs {
    /// Output folder (must not exist, or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Start from a preset: `val` (the fixed benchmark) or `train`; flags override its values.
    #[arg(long)]
    preset: Option<String>,
    /// Number of videos.
    #[arg(long)]
    videos: Option<usize>,
    /// Frames per video.
    #[arg(long)]
    frames: Option<usize>,
    /// Frame width in pixels.
    #[arg(long)]
    width: Option<usize>,
    /// Frame height in pixels.
    #[arg(long)]
    height: Option<usize>,
    /// Tracks per video.
    #[arg(long)]
    tracks: Option<usize>,
    /// Moving objects per video, `N` or `MIN-MAX`.
    #[arg(long)]
    objects: Option<String>,
    /// Random seed (the output is a function of the options and the seed only).
    #[arg(long)]
    seed: Option<u64>,
    /// Share of videos with a static camera, in [0, 1].
    #[arg(long)]
    static_camera_share: Option<f64>,
    /// Share of tracks on moving objects, in [0, 1].
    #[arg(long)]
    dynamic_share: Option<f64>,
    /// Folder of photographs (JPEG/PNG) to crop textures from, besides procedural ones.
    #[arg(long)]
    textures: Option<PathBuf>,
    /// Share of surfaces textured with photographs when --textures is given, in [0, 1].
    #[arg(long)]
    photo_share: Option<f64>,
    /// Rays per pixel along each axis for anti-aliasing (1 = none, at most 4).
    #[arg(long)]
    supersample: Option<usize>,
    /// Also draw each video's ground truth to `<video>/preview.gif`.
    #[arg(long)]
    preview: bool,
}

#[derive(Args)]
struct DatasetArgs {
    /// Dataset file or folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Dataset format.
    #[arg(long, value_enum, default_value = "auto")]
    format: Format,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Protocol {
    Tapnet,
    Pointst3r,
}

#[derive(Args)]
struct EvalArgs {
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

#[derive(Args)]
struct ShowArgs {
    #[command(flatten)]
    dataset: DatasetArgs,
    /// Video to draw: its name or its index.
    #[arg(long, default_value = "0")]
    video: String,
    /// Output: `.gif` (animated) or `.png` (a strip of frames).
    #[arg(long)]
    out: PathBuf,
    /// Draw at most this many tracks (evenly spaced through the dataset's order).
    #[arg(long, default_value_t = 64)]
    max_tracks: usize,
    /// Trail length in frames.
    #[arg(long, default_value_t = 8)]
    trail: usize,
    /// Scale of the output relative to the stored frames.
    #[arg(long, default_value_t = 1.0)]
    scale: f32,
    /// Frames per second of the GIF.
    #[arg(long, default_value_t = 10)]
    fps: u32,
    /// Frames in the PNG strip.
    #[arg(long, default_value_t = 6)]
    strip_frames: usize,
    /// Replace the output file if it exists.
    #[arg(long)]
    force: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Synth(a) => cmd_synth(a),
        Command::Eval(a) => cmd_eval(a),
        Command::Show(a) => cmd_show(a),
        Command::Track(a) => cmd_track(a),
        Command::Quantize(a) => cmd_quantize(a),
        Command::Info(a) => cmd_info(a),
        Command::Report(a) => cmd_report(a),
        Command::ReportWorker(a) => cmd_report_worker(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if is_broken_pipe(&e) {
                return ExitCode::SUCCESS;
            }
            eprintln!("pointst3r: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Refuses to write `out` over an existing file (unless `force`) or over any of `inputs`.
fn check_output(out: &Path, force: bool, inputs: &[&Path]) -> Result<()> {
    let canon = |p: &Path| std::fs::canonicalize(p).ok();
    if let Some(o) = canon(out) {
        for i in inputs {
            if let Some(i) = canon(i) {
                if o == i || o.starts_with(&i) {
                    bail!(
                        "{}: refusing to write an output over an input",
                        out.display()
                    );
                }
            }
        }
        if !force {
            bail!(
                "{}: already exists (pass --force to replace it)",
                out.display()
            );
        }
        if o.is_dir() {
            bail!("{}: is a folder, expected a file name", out.display());
        }
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            bail!(
                "{}: the folder {} does not exist",
                out.display(),
                parent.display()
            );
        }
    }
    Ok(())
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg:<12} [{bar:30}] {pos}/{len} {wide_msg} ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn cmd_synth(a: SynthArgs) -> Result<()> {
    let mut cfg = match &a.preset {
        Some(p) => synth::SynthConfig::preset(p)?,
        None => synth::SynthConfig::default(),
    };
    if let Some(v) = a.videos {
        cfg.videos = v;
    }
    if let Some(v) = a.frames {
        cfg.frames = v;
    }
    if let Some(v) = a.width {
        cfg.width = v;
    }
    if let Some(v) = a.height {
        cfg.height = v;
    }
    if let Some(v) = a.tracks {
        cfg.tracks = v;
    }
    if let Some(o) = &a.objects {
        cfg.objects = parse_range(o).with_context(|| format!("--objects {o}"))?;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.static_camera_share {
        cfg.static_camera_share = v;
    }
    if let Some(v) = a.dynamic_share {
        cfg.dynamic_share = v;
    }
    if let Some(v) = a.photo_share {
        cfg.photo_share = v;
    }
    if let Some(v) = a.supersample {
        cfg.supersample = v;
    }
    if a.textures.is_some() {
        cfg.textures = a.textures.clone();
    }
    let pb = bar(cfg.videos as u64, "synth");
    let start = std::time::Instant::now();
    synth::generate(&cfg, &a.out, &|name: &str| {
        pb.set_message(name.to_string());
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "wrote {} videos of {} frames at {}x{} to {} in {:.1} s ({:.1} videos/minute)",
        cfg.videos,
        cfg.frames,
        cfg.width,
        cfg.height,
        a.out.display(),
        secs,
        cfg.videos as f64 * 60.0 / secs.max(1e-9)
    );
    if a.preview {
        let ds = data::open(&a.out, Format::Synth)?;
        let pb = bar(ds.len() as u64, "preview");
        for i in 0..ds.len() {
            let video = ds.video(i)?;
            let out = a.out.join(&video.name).join("preview.gif");
            draw_video(
                &video,
                ds.path(),
                &out,
                &viz::Style {
                    scale: 0.5,
                    ..Default::default()
                },
                64,
                10,
                6,
            )?;
            pb.inc(1);
        }
        pb.finish_and_clear();
    }
    Ok(())
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (lo, hi) = match s.split_once('-') {
        Some((a, b)) => (a.trim().parse()?, b.trim().parse()?),
        None => {
            let n = s.trim().parse()?;
            (n, n)
        }
    };
    if lo > hi {
        bail!("the minimum {lo} is above the maximum {hi}");
    }
    Ok((lo, hi))
}

fn cmd_eval(a: EvalArgs) -> Result<()> {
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
        track_io::write_atomic(j, report.to_json().as_bytes())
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
    let mut tracker = eval_model_tracker(a, mp)?;
    let pb = mp.add(bar(ds.len() as u64, "eval"));
    let report = eval::pointst3r::evaluate(ds, &mut tracker, &mut |name| {
        pb.set_message(name.to_string());
        pb.inc(1);
    })?;
    pb.finish_and_clear();
    print!("{}", report.table());
    if let Some(j) = &a.json {
        track_io::write_atomic(j, report.to_json().as_bytes())
            .with_context(|| format!("writing {}", j.display()))?;
    }
    Ok(())
}

fn cmd_show(a: ShowArgs) -> Result<()> {
    let ds_path = a.dataset.dataset.as_path();
    check_output(&a.out, a.force, &[ds_path])?;
    let ds = data::open(ds_path, a.dataset.format)
        .with_context(|| format!("opening dataset {}", ds_path.display()))?;
    let index = match (0..ds.len()).find(|&i| ds.name(i) == a.video) {
        Some(i) => i,
        None => match a.video.parse::<usize>() {
            Ok(i) if i < ds.len() => i,
            _ => bail!(
                "{}: no video named or numbered `{}` (it has {} videos, the first `{}`)",
                ds_path.display(),
                a.video,
                ds.len(),
                if ds.is_empty() { "" } else { ds.name(0) }
            ),
        },
    };
    if !(a.scale > 0.0 && a.scale <= 8.0) {
        bail!("--scale {} must be in (0, 8]", a.scale);
    }
    let video = ds.video(index)?;
    let style = viz::Style {
        trail: a.trail,
        scale: a.scale,
        radius: (3.0 * a.scale).max(2.0),
    };
    draw_video(
        &video,
        ds.path(),
        &a.out,
        &style,
        a.max_tracks,
        a.fps,
        a.strip_frames,
    )?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

fn draw_video(
    video: &data::Video,
    source: &Path,
    out: &Path,
    style: &viz::Style,
    max_tracks: usize,
    fps: u32,
    strip_frames: usize,
) -> Result<()> {
    let n = video.num_tracks();
    let keep: Vec<usize> = if n <= max_tracks {
        (0..n).collect()
    } else {
        (0..max_tracks).map(|k| k * n / max_tracks).collect()
    };
    let tracks = video.tracks.select(ndarray::Axis(0), &keep);
    let occ = video.occluded.select(ndarray::Axis(0), &keep);
    let frames = (0..video.num_frames()).map(|t| video.frames.get(t, source));
    let drawn = viz::render(frames, tracks.view(), occ.view(), style)?;
    match out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("gif") => viz::write_gif(out, &drawn, fps)?,
        Some("png") => {
            let img = viz::strip(&drawn, strip_frames, 3).context("the video has no frames")?;
            track_io::save_png_atomic(&img, out)
                .with_context(|| format!("writing {}", out.display()))?;
        }
        _ => bail!("{}: the output must end in .gif or .png", out.display()),
    }
    Ok(())
}

/// The committed default bundle (the library's [`pointst3r::runtime::bundle::default_dir`]).
fn default_model(precision: Option<&str>) -> Result<PathBuf> {
    Ok(pointst3r::runtime::bundle::default_dir(precision)?)
}

fn cmd_track(a: TrackArgs) -> Result<()> {
    let start = std::time::Instant::now();
    let src = FrameSource::open(&a.frames)
        .with_context(|| format!("opening frames {}", a.frames.display()))?;
    let size = src.size();
    let queries = match (&a.queries, a.grid) {
        (Some(q), _) => track_io::read_queries(q, size)
            .with_context(|| format!("reading queries {}", q.display()))?,
        (None, Some(n)) => {
            if n == 0 || n > 1000 {
                bail!("--grid {n}: give 1 to 1000 points per side");
            }
            track_io::grid_queries(n, a.grid_frame, size)
        }
        (None, None) => bail!("give --queries FILE or --grid N"),
    };
    let mut inputs: Vec<&Path> = vec![a.frames.as_path()];
    if let Some(q) = &a.queries {
        inputs.push(q);
    }
    if a.out.is_none() && a.viz.is_none() {
        bail!("nothing to write: give --out tracks.csv|.json|.npz and/or --viz out.gif|DIR");
    }
    if let Some(o) = &a.out {
        check_output(o, a.force, &inputs)?;
        let ext = o.extension().and_then(|e| e.to_str()).unwrap_or("");
        if !["csv", "json", "npz"].contains(&ext.to_ascii_lowercase().as_str()) {
            bail!(
                "{}: the tracks file must end in .csv, .json or .npz",
                o.display()
            );
        }
    }
    let viz_ext = a
        .viz
        .as_ref()
        .and_then(|v| v.extension())
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let viz_dir = a
        .viz
        .as_ref()
        .is_some_and(|v| v.is_dir() || viz_ext.is_none());
    if let Some(e) = viz_ext.as_deref().filter(|_| !viz_dir) {
        if e != "gif" && e != "png" {
            bail!("--viz: give an animated .gif, a .png strip, or a folder (no extension)");
        }
    }
    if let Some(v) = &a.viz {
        if viz_dir {
            if v.is_dir() && std::fs::read_dir(v)?.next().is_some() && !a.force {
                bail!(
                    "{}: the folder is not empty (pass --force to write into it)",
                    v.display()
                );
            }
        } else {
            check_output(v, a.force, &inputs)?;
        }
    }
    let dir = match &a.model {
        Some(d) => d.clone(),
        None => default_model(a.precision.as_deref())?,
    };
    let mut opts = TrackerOptions {
        three_d: a.three_d,
        refine: a.refine,
        frames_hint: src.len_hint().unwrap_or(0),
        ..TrackerOptions::default()
    };
    if let Some(n) = a.threads {
        opts.threads = n.max(1);
    }
    let bundle =
        Bundle::open(&dir).with_context(|| format!("opening model bundle {}", dir.display()))?;
    warn_if_slow(&bundle);
    let (iw, ih) = bundle.input_size();
    eprintln!(
        "model {} takes {iw}x{ih} frames; the video's {}x{} are resized to it",
        bundle.manifest().name,
        size.0,
        size.1
    );
    if let Some(w) = bundle.aspect_warning(size) {
        eprintln!("pointst3r: warning: {w}");
    }
    let net = Network::load_with(&bundle, opts.load_options())
        .with_context(|| format!("loading model bundle {}", dir.display()))?;
    let loaded = start.elapsed();
    let mut tracker = PointTracker::new(net.into(), size, &queries, opts)?;
    let pb = match src.len_hint() {
        Some(t) => bar(PointTracker::pairs_needed(&queries, t) as u64, "track"),
        None => {
            let pb = ProgressBar::new_spinner();
            pb.set_style(
                ProgressStyle::with_template("{spinner} {pos} frame pairs decoded ({per_sec})")
                    .expect("valid template"),
            );
            pb
        }
    };
    let p = pb.clone();
    tracker.on_pair(move || p.inc(1));
    let mut chunk = Vec::with_capacity(opts.threads);
    for frame in src.frames()? {
        chunk.push(frame?);
        if chunk.len() == opts.threads {
            tracker.push_frames(&chunk)?;
            chunk.clear();
        }
    }
    if !chunk.is_empty() {
        tracker.push_frames(&chunk)?;
    }
    pb.finish_and_clear();
    let tracks = tracker.tracks()?;
    let secs = (start.elapsed() - loaded).as_secs_f64();
    let frames = tracks.num_frames();
    if let Some(o) = &a.out {
        track_io::write_tracks(o, &tracks, &queries, size, a.three_d)
            .with_context(|| format!("writing {}", o.display()))?;
        eprintln!("wrote {}", o.display());
    }
    if let Some(v) = &a.viz {
        let pred = tracks.to_prediction();
        let style = viz::Style {
            trail: a.trail,
            ..Default::default()
        };
        let images = viz::render(
            src.frames()?,
            pred.tracks.view(),
            pred.occluded.view(),
            &style,
        )?;
        if viz_dir {
            std::fs::create_dir_all(v).with_context(|| format!("creating {}", v.display()))?;
            for (t, img) in images.iter().enumerate() {
                let p = v.join(format!("{t:05}.png"));
                track_io::save_png_atomic(img, &p)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
        } else if viz_ext.as_deref() == Some("png") {
            let img = viz::strip(&images, 6, 3).context("no frames to draw")?;
            track_io::save_png_atomic(&img, v)
                .with_context(|| format!("writing {}", v.display()))?;
        } else {
            viz::write_gif(v, &images, a.fps)?;
        }
        eprintln!("wrote {}", v.display());
    }
    eprintln!(
        "tracked {} queries through {} frames of {}x{} in {:.2} s ({:.1} frames/s; model load {:.2} s)",
        queries.len(),
        frames,
        size.0,
        size.1,
        secs,
        frames as f64 / secs.max(1e-9),
        loaded.as_secs_f64()
    );
    Ok(())
}

fn cmd_quantize(a: QuantizeArgs) -> Result<()> {
    use pointst3r_quantize::{quantize_bundle, BundleOptions, Precision};
    let precision = Precision::parse(&a.to).expect("clap checked the value");
    // Validate the source the way the runtime will read it (checksums included).
    let src = Bundle::open(&a.model).with_context(|| format!("opening {}", a.model.display()))?;
    if a.budget.is_some() && precision != Precision::Int8 {
        bail!("--budget chooses int8 layers to keep in float: it needs --to int8");
    }
    if let Some(b) = a.budget {
        if !(b.is_finite() && b >= 0.0) {
            bail!("--budget {b} must be a finite, non-negative delta_avg (x100)");
        }
    }
    if a.out.exists()
        && std::fs::read_dir(&a.out)
            .map(|mut d| d.next().is_some())
            .unwrap_or(true)
    {
        bail!(
            "{}: exists and is not empty; the quantizer never overwrites (choose a new --out)",
            a.out.display()
        );
    }
    let mut opts = BundleOptions {
        precision,
        keep_float: a.keep_float.clone(),
        keep_exact: false,
        per_token: !a.per_tensor,
        calibration: None,
        name: a.name.clone(),
    };
    if let Some(ds) = &a.calibrate {
        if precision != Precision::Int8 {
            eprintln!("note: per-layer sensitivity is measured for int8 layers; recording it for the {} bundle", a.to);
        }
        let pairs = pointst3r::calibrate::calibration_pairs(ds, a.calib_pairs.max(1))
            .with_context(|| format!("calibration pairs from {}", ds.display()))?;
        let pb = bar(0, "sensitivity");
        let sens = pointst3r::calibrate::layer_sensitivity(
            &src,
            &pairs,
            opts.per_token,
            0,
            &mut |i, n, node| {
                pb.set_length(n as u64);
                pb.set_position(i as u64);
                pb.set_message(node.to_string());
            },
        )?;
        pb.finish_and_clear();
        let mut md = format!(
            "## Calibration\n\nPer-layer sensitivity on {} frame pairs of `{}`: mean descriptor cosine with fp32 when only that layer is int8 (most sensitive first).\n\n| graph | layer | cosine | 1 - cosine |\n|---|---|---|---|\n",
            pairs.len(),
            ds.display()
        );
        for l in sens.iter().take(10) {
            md += &format!(
                "| {} | `{}` | {:.7} | {:.2e} |\n",
                l.graph,
                l.node,
                l.cosine,
                1.0 - l.cosine
            );
        }
        let mut chosen: Vec<String> = Vec::new();
        let mut trials = Vec::new();
        if let Some(budget) = a.budget {
            // The user's --keep-float patterns, as exact layer names.
            let user: Vec<String> = sens
                .iter()
                .filter(|l| a.keep_float.iter().any(|k| l.node.contains(k.as_str())))
                .map(|l| l.node.clone())
                .collect();
            let score = |dir: &Path| -> Result<f64> {
                let b = Bundle::open(dir)?;
                let mut t = ModelTracker::load(&b, TrackerOptions::default())?;
                let ds_ = data::open(ds, Format::Auto)?;
                let r = eval::evaluate(ds_.as_ref(), &mut t, QueryMode::First, None, &mut |_| {})?;
                Ok(100.0 * r.mean.get("average_pts_within_thresh").unwrap_or(f64::NAN))
            };
            let base = score(&a.model)?;
            let tmp = a.out.with_extension("calibrating");
            if tmp.exists() {
                bail!(
                    "{} exists: it is where --budget writes its trial bundles; move it away",
                    tmp.display()
                );
            }
            let mut k = 0usize;
            loop {
                let keep: Vec<String> = user
                    .iter()
                    .cloned()
                    .chain(sens.iter().take(k).map(|l| l.node.clone()))
                    .collect();
                let o = BundleOptions {
                    keep_float: keep.clone(),
                    keep_exact: true,
                    ..opts.clone()
                };
                quantize_bundle(&a.model, &tmp, &o)?;
                let d = score(&tmp)?;
                std::fs::remove_dir_all(&tmp)
                    .with_context(|| format!("removing {}", tmp.display()))?;
                eprintln!(
                    "budget: {k} most sensitive layers in float: delta_avg {d:.2} (fp32 {base:.2})"
                );
                trials.push(serde_json::json!({"float_layers": k, "delta_avg": d}));
                if base - d <= budget || k >= sens.len() {
                    chosen = keep;
                    md += &format!(
                        "\nBudget {budget} delta_avg (x100) on `{}`: fp32 {base:.2}; kept in float the {k} most sensitive layers, int8 {d:.2}.\n",
                        ds.display()
                    );
                    break;
                }
                k = if k == 0 { 1 } else { (k * 2).min(sens.len()) };
            }
            opts.keep_float = chosen.clone();
            opts.keep_exact = true;
        }
        let json = serde_json::json!({
            "dataset": ds, "pairs": pairs.len(), "metric": "mean descriptor cosine with fp32, only this layer int8",
            "sensitivity": sens, "budget": a.budget, "budget_trials": trials, "kept_float": chosen,
        });
        opts.calibration = Some((json, md));
    }
    let r = quantize_bundle(&a.model, &a.out, &opts)?;
    for (g, layers) in &r.graphs {
        let count = |p: &str| layers.iter().filter(|l| l.precision == p).count();
        eprintln!(
            "{g}: {} weighted layers: {} int8, {} int8-weights, {} fp16, {} fp32",
            layers.len(),
            count("int8"),
            count("int8-weights"),
            count("fp16"),
            count("fp32")
        );
    }
    eprintln!(
        "wrote {} ({}): {:.1} MB, {:.2}x smaller than the source",
        r.out.display(),
        r.name,
        r.bytes_out as f64 / 1e6,
        r.bytes_in as f64 / r.bytes_out.max(1) as f64
    );
    // The new bundle must open and load like any other.
    let b = Bundle::open(&r.out).with_context(|| format!("checking {}", r.out.display()))?;
    Network::load(&b).with_context(|| format!("loading {}", r.out.display()))?;
    warn_if_slow(&b);
    Ok(())
}

/// Prints the CPU warning for `bundle`'s precision, if this CPU would run it slowly.
fn warn_if_slow(bundle: &Bundle) {
    let cpu = pointst3r::runtime::cpu::CpuFeatures::detect();
    if let Some(w) = cpu.warning_for(&bundle.manifest().precision) {
        eprintln!("pointst3r: {w}");
    }
}

fn cpu_name() -> String {
    pointst3r::runtime::cpu::cpu_name()
}

fn cmd_info(a: InfoArgs) -> Result<()> {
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
        pointst3r::runtime::i8gemm::I8Isa::detect().name(),
        if cpu.int8_ours() {
            "available"
        } else {
            "not available (no AVX2 / AVX-512BW)"
        }
    );
    let dir = match &a.model {
        Some(m) => m.clone(),
        None => default_model(a.precision.as_deref())?,
    };
    let bundle = Bundle::open(&dir).with_context(|| format!("opening {}", dir.display()))?;
    let m = bundle.manifest();
    let bytes: u64 = m.files.values().map(|f| f.bytes).sum();
    println!(
        "\nbundle: {} ({}), precision {}, {:.1} MB on disk, input {}x{}",
        m.name,
        dir.display(),
        m.precision,
        bytes as f64 / 1e6,
        m.input.width,
        m.input.height
    );
    let text = std::fs::read_to_string(bundle.manifest_path())?;
    let json: serde_json::Value = serde_json::from_str(&text)?;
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
    let choices = pointst3r::runtime::int8linear::int8_choices();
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
    Ok(())
}

fn cmd_report_worker(a: ReportWorkerArgs) -> Result<()> {
    let row = pointst3r::report::run_worker(
        &a.dataset,
        &a.model,
        &a.predictions,
        a.threads,
        a.latency_frames,
        &mut |m| eprintln!("  {}: {m}", a.model.display()),
    )?;
    track_io::write_atomic(&a.json, serde_json::to_string_pretty(&row)?.as_bytes())
        .with_context(|| format!("writing {}", a.json.display()))?;
    Ok(())
}

fn cmd_report(a: ReportArgs) -> Result<()> {
    use pointst3r::report::{self, BundleRow, Fidelity};
    if a.latency_frames < 2 {
        bail!(
            "--latency-frames {}: needs at least 2 (the first frame is not timed)",
            a.latency_frames
        );
    }
    let outputs = ["report.md", "report.json", "report.svg"].map(|f| a.out.join(f));
    for o in &outputs {
        if o.exists() && !a.force {
            bail!(
                "{} exists (give --force to replace the report)",
                o.display()
            );
        }
    }
    let work = a.out.join("work");
    if work.exists() {
        if !a.force {
            bail!(
                "{} exists (give --force to replace the report)",
                work.display()
            );
        }
        std::fs::remove_dir_all(&work).with_context(|| format!("clearing {}", work.display()))?;
    }
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    for m in &a.models {
        Bundle::open(m).with_context(|| format!("opening model bundle {}", m.display()))?;
    }
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let exe = std::env::current_exe().context("locating the pointst3r executable")?;
    let pb = bar(a.models.len() as u64, "bundles");
    let mut rows: Vec<BundleRow> = Vec::new();
    for (i, m) in a.models.iter().enumerate() {
        pb.set_message(m.display().to_string());
        let json = work.join(format!("{i}.json"));
        let preds = work.join(format!("{i}.npz"));
        let status = std::process::Command::new(&exe)
            .arg("report-worker")
            .arg("--dataset")
            .arg(&a.dataset)
            .arg("--model")
            .arg(m)
            .arg("--predictions")
            .arg(&preds)
            .arg("--json")
            .arg(&json)
            .arg("--threads")
            .arg(threads.to_string())
            .arg("--latency-frames")
            .arg(a.latency_frames.to_string())
            .status()
            .with_context(|| format!("running the report worker for {}", m.display()))?;
        if !status.success() {
            bail!("measuring {} failed ({status})", m.display());
        }
        let text = std::fs::read_to_string(&json)
            .with_context(|| format!("reading {}", json.display()))?;
        rows.push(
            serde_json::from_str(&text).with_context(|| format!("parsing {}", json.display()))?,
        );
        pb.inc(1);
    }
    pb.finish_and_clear();
    let ref_ix = rows.iter().position(|r| r.precision == "fp32").unwrap_or(0);
    let reference = rows[ref_ix].clone();
    let ref_net = Network::load(&Bundle::open(&reference.bundle)?)?;
    for (i, row) in rows.iter_mut().enumerate() {
        if i == ref_ix {
            continue;
        }
        let (w1, w2, occ) =
            report::track_agreement(&a.dataset, &reference.predictions, &row.predictions)?;
        let net = Network::load(&Bundle::open(&row.bundle)?)?;
        let cos = report::descriptor_cosine(&a.dataset, &ref_net, &net)?;
        row.fidelity = Some(Fidelity {
            reference: reference.name.clone(),
            within_1px: w1,
            within_2px: w2,
            occlusion_agreement: occ,
            desc_cosine: cos,
        });
    }
    let cpu = format!(
        "{} ({})",
        cpu_name(),
        pointst3r::runtime::cpu::CpuFeatures::detect().summary()
    );
    let md = report::markdown(&rows, &a.dataset, &cpu);
    let svg = report::svg_plot(
        &rows,
        &format!("delta_avg vs latency on {}", a.dataset.display()),
    );
    let json = serde_json::json!({"dataset": a.dataset, "cpu": cpu, "reference": reference.name, "bundles": rows});
    track_io::write_atomic(&outputs[0], md.as_bytes())
        .with_context(|| format!("writing {}", outputs[0].display()))?;
    track_io::write_atomic(&outputs[1], serde_json::to_string_pretty(&json)?.as_bytes())
        .with_context(|| format!("writing {}", outputs[1].display()))?;
    track_io::write_atomic(&outputs[2], svg.as_bytes())
        .with_context(|| format!("writing {}", outputs[2].display()))?;
    print!("{md}");
    eprintln!(
        "wrote {}, {}, {}",
        outputs[0].display(),
        outputs[1].display(),
        outputs[2].display()
    );
    Ok(())
}
