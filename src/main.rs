//! The `pointst3r` command line: parses the arguments and dispatches to one subcommand of
//! [`cli`] (one file each).

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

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
    Synth(cli::synth::SynthArgs),
    /// Score a tracker, or a tracker's predictions, on a dataset with the TAP-Vid metrics.
    Eval(cli::eval::EvalArgs),
    /// Draw a dataset's ground-truth tracks over its frames (animated GIF or PNG strip).
    Show(cli::show::ShowArgs),
    /// Track points through a video (a folder of frames or a video file) with a model bundle.
    Track(cli::track::TrackArgs),
    /// Write an fp16 / int8 / int8-weights variant of an fp32 model bundle.
    Quantize(cli::quantize::QuantizeArgs),
    /// The CPU's features, the kernels tract chose for a bundle and its precision per layer.
    Info(cli::info::InfoArgs),
    /// Bundles side by side on a dataset: bytes, peak RSS, load time, ms per frame, scores and
    /// fidelity to the fp32 bundle, as markdown, JSON and an accuracy-vs-latency SVG.
    Report(cli::report::ReportArgs),
    /// One bundle of `report`, in its own process (for its own peak RSS).
    #[command(hide = true)]
    ReportWorker(cli::report::ReportWorkerArgs),
}

fn main() -> ExitCode {
    let args = Cli::parse();
    let result = match args.command {
        Command::Synth(a) => cli::synth::cmd_synth(a),
        Command::Eval(a) => cli::eval::cmd_eval(a),
        Command::Show(a) => cli::show::cmd_show(a),
        Command::Track(a) => cli::track::cmd_track(a),
        Command::Quantize(a) => cli::quantize::cmd_quantize(a),
        Command::Info(a) => cli::info::cmd_info(a),
        Command::Report(a) => cli::report::cmd_report(a),
        Command::ReportWorker(a) => cli::report::cmd_report_worker(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if cli::is_broken_pipe(&e) {
                return ExitCode::SUCCESS;
            }
            eprintln!("pointst3r: {e:#}");
            ExitCode::FAILURE
        }
    }
}
