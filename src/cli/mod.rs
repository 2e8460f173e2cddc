//! The subcommands: one file each, its clap arguments and its body. They call the library;
//! the library never calls them. `main.rs` parses and dispatches.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::data::Format;
use pointst3r::{Bundle, Decode, ViterbiParams};

pub mod eval;
pub mod info;
pub mod quantize;
pub mod report;
pub mod show;
pub mod synth;
pub mod track;

/// How matches become tracks (`track`, `eval`).
#[derive(Args)]
pub struct DecodeArgs {
    /// `argmax`: each target frame's cosine argmax on its own (the paper's tracker).
    /// `viterbi`: a path through each query's best local maxima along the video, outward from
    /// its query frame, with a motion cost (offline unless --lag; README "Decoding").
    #[arg(long, value_enum, default_value = "argmax")]
    pub decode: DecodeKind,
    /// Viterbi: candidates (local maxima of the cosine map) per query and frame.
    #[arg(long, default_value_t = ViterbiParams::default().k)]
    pub viterbi_k: usize,
    /// Viterbi: motion scale, pixels of the frame scaled to 256 pixels wide.
    #[arg(long, default_value_t = ViterbiParams::default().sigma)]
    pub viterbi_sigma: f32,
    /// Viterbi: jump length beyond which a jump costs no more (same pixels as the sigma).
    #[arg(long, default_value_t = ViterbiParams::default().cap)]
    pub viterbi_cap: f32,
    /// Viterbi: cosine units per unit of motion cost.
    #[arg(long, default_value_t = ViterbiParams::default().temperature)]
    pub viterbi_temperature: f32,
    /// Viterbi: share of the motion cost a step into or out of a frame the visibility head
    /// calls occluded pays, 0 to 1 (0: free, the point can be re-found anywhere after an
    /// occlusion; 1: the head's call plays no part in the path).
    #[arg(long, default_value_t = ViterbiParams::default().occluded_motion)]
    pub viterbi_occluded_motion: f32,
    /// Viterbi, streaming: fixed-lag smoothing, each frame's points final L frames after it
    /// arrives (0: at once), as a live stream would get them; without it, the offline path
    /// over the whole video.
    #[arg(long, value_name = "L")]
    pub lag: Option<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DecodeKind {
    Argmax,
    Viterbi,
}

impl DecodeArgs {
    /// `--lag`, refused without `--decode viterbi`.
    pub fn lag(&self) -> Result<Option<usize>> {
        if self.lag.is_some() && self.decode != DecodeKind::Viterbi {
            bail!("--lag is the streaming Viterbi decoder's: add --decode viterbi");
        }
        Ok(self.lag)
    }

    pub fn decode(&self) -> Result<Decode> {
        Ok(match self.decode {
            DecodeKind::Argmax => Decode::Argmax,
            DecodeKind::Viterbi => {
                let p = ViterbiParams {
                    k: self.viterbi_k,
                    sigma: self.viterbi_sigma,
                    cap: self.viterbi_cap,
                    temperature: self.viterbi_temperature,
                    occluded_motion: self.viterbi_occluded_motion,
                };
                if let Err(e) = p.validate() {
                    // "viterbi sigma -1 ..." -> "--viterbi-sigma -1 ...".
                    let e = e.trim_start_matches("viterbi ");
                    bail!(
                        "--viterbi-{}",
                        e.replacen("occluded motion", "occluded-motion", 1)
                    );
                }
                Decode::Viterbi(p)
            }
        })
    }
}

#[derive(Args)]
pub struct DatasetArgs {
    /// Dataset file or folder.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Dataset format.
    #[arg(long, value_enum, default_value = "auto")]
    pub format: Format,
}

pub(crate) fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Refuses to write `out` over an existing file (unless `force`) or over any of `inputs`.
pub(crate) fn check_output(out: &Path, force: bool, inputs: &[&Path]) -> Result<()> {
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

pub(crate) fn bar(len: u64, what: &str) -> ProgressBar {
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

/// The bundle `--model` names, else the default one (the library's
/// [`pointst3r::runtime::bundle::open_default`]: `$POINTST3R_MODEL`, the bundle compiled into an
/// `embed-model` build, then the folders beside the executable and the source tree's).
pub(crate) fn open_model(
    model: Option<&std::path::Path>,
    precision: Option<&str>,
) -> Result<Bundle> {
    use anyhow::Context;
    match model {
        Some(d) => Bundle::open(d).with_context(|| format!("opening model bundle {}", d.display())),
        None => pointst3r::runtime::bundle::open_default(precision)
            .context("opening the default model bundle"),
    }
}

/// Prints the CPU warning for `bundle`'s precision, if this CPU would run it slowly.
pub(crate) fn warn_if_slow(bundle: &Bundle) {
    let cpu = pointst3r::runtime::cpu::CpuFeatures::detect();
    if let Some(w) = cpu.warning_for(&bundle.manifest().precision) {
        eprintln!("pointst3r: {w}");
    }
}

pub(crate) fn cpu_name() -> String {
    pointst3r::runtime::cpu::cpu_name()
}
