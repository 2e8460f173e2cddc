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
    /// `viterbi` (the default): a path through each query's best local maxima along the video,
    /// outward from its query frame, with a motion cost (offline unless --lag; README
    /// "Decoding"; better on the val preset: 35.1 against 32.1 delta_avg). `argmax`: each target
    /// frame's cosine argmax on its own (the paper's tracker; `--protocol pointst3r` always).
    #[arg(long, value_enum)]
    pub decode: Option<DecodeKind>,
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
    /// Viterbi: the query's own position is always a candidate (its pixel's cosine as its
    /// score), so a point that does not move can stay put whatever the map's peaks (on by
    /// default; `--viterbi-stay false` decodes over the map's peaks alone).
    #[arg(long, value_name = "BOOL", default_value_t = ViterbiParams::default().stay,
          action = clap::ArgAction::Set)]
    pub viterbi_stay: bool,
    /// Viterbi, streaming: fixed-lag smoothing, each frame's points final L frames after it
    /// arrives (0: at once), as a live stream would get them, with candidates kept for the
    /// last L + 1 frames only; without it, the offline path over the whole video (`track` takes
    /// lag 8 when the video's candidates would pass 1 GiB, or its length is unknown).
    #[arg(long, value_name = "L")]
    pub lag: Option<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DecodeKind {
    Argmax,
    Viterbi,
}

/// The lag `track` streams with when the offline path's candidates would not fit
/// [`OFFLINE_CANDIDATE_BUDGET`] (on val, lag 8 scores as the offline path: README "Decoding").
pub const AUTO_LAG: usize = 8;

/// Bytes of Viterbi candidates `track` keeps for the offline path before it takes
/// [`AUTO_LAG`] instead (256 queries x ~3,600 frames at k 48).
pub const OFFLINE_CANDIDATE_BUDGET: u64 = 1 << 30;

impl DecodeArgs {
    /// The decoder asked for: Viterbi unless `--decode argmax`.
    pub fn kind(&self) -> DecodeKind {
        self.decode.unwrap_or(DecodeKind::Viterbi)
    }

    /// `--lag`, refused with `--decode argmax`.
    pub fn lag(&self) -> Result<Option<usize>> {
        if self.lag.is_some() && self.kind() != DecodeKind::Viterbi {
            bail!("--lag is the streaming Viterbi decoder's: drop --decode argmax");
        }
        Ok(self.lag)
    }

    /// `--lag`, or for the offline Viterbi path over a video whose candidates would pass
    /// [`OFFLINE_CANDIDATE_BUDGET`] (or whose length is unknown, `frames` None),
    /// [`AUTO_LAG`]; with the reason when it chose the lag itself.
    pub fn lag_for(
        &self,
        decode: &Decode,
        queries: usize,
        frames: Option<usize>,
    ) -> Result<(Option<usize>, Option<String>)> {
        let lag = self.lag()?;
        if lag.is_some() || !matches!(decode, Decode::Viterbi(_)) {
            return Ok((lag, None));
        }
        let why = match frames {
            None => "the video's length is unknown".to_string(),
            Some(t) => {
                let bytes = decode.offline_candidate_bytes(queries, t);
                if bytes <= OFFLINE_CANDIDATE_BUDGET {
                    return Ok((None, None));
                }
                format!(
                    "the offline path would keep {:.1} GiB of candidates ({queries} queries x {t} \
                     frames)",
                    bytes as f64 / f64::from(1u32 << 30)
                )
            }
        };
        Ok((
            Some(AUTO_LAG),
            Some(format!(
                "decoding with --lag {AUTO_LAG} (candidates of the last {} frames only): {why}; \
                 give --lag L to choose",
                AUTO_LAG + 1
            )),
        ))
    }

    pub fn decode(&self) -> Result<Decode> {
        Ok(match self.kind() {
            DecodeKind::Argmax => Decode::Argmax,
            DecodeKind::Viterbi => {
                let p = ViterbiParams {
                    k: self.viterbi_k,
                    sigma: self.viterbi_sigma,
                    cap: self.viterbi_cap,
                    temperature: self.viterbi_temperature,
                    occluded_motion: self.viterbi_occluded_motion,
                    stay: self.viterbi_stay,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn args(decode: Option<DecodeKind>, lag: Option<usize>) -> DecodeArgs {
        let p = ViterbiParams::default();
        DecodeArgs {
            decode,
            viterbi_k: p.k,
            viterbi_sigma: p.sigma,
            viterbi_cap: p.cap,
            viterbi_temperature: p.temperature,
            viterbi_occluded_motion: p.occluded_motion,
            viterbi_stay: p.stay,
            lag,
        }
    }

    #[test]
    fn track_takes_a_lag_only_when_the_offline_candidates_would_not_fit() {
        let a = args(None, None);
        let d = a.decode().unwrap();
        assert!(matches!(d, Decode::Viterbi(_)), "Viterbi by default");
        // 256 queries x 48 candidates x 24 bytes = 294,912 bytes a frame: 3,640 frames fit in
        // 1 GiB (1,073,479,680 bytes), 3,641 do not (1,073,774,592).
        assert_eq!(d.offline_candidate_bytes(256, 3640), 1_073_479_680);
        assert_eq!(a.lag_for(&d, 256, Some(3640)).unwrap(), (None, None));
        let (lag, why) = a.lag_for(&d, 256, Some(3641)).unwrap();
        assert_eq!(lag, Some(AUTO_LAG));
        let why = why.unwrap();
        assert!(
            why.contains("1.0 GiB") && why.contains("3641 frames"),
            "{why}"
        );
        // Unknown length: the lag.
        let (lag, why) = a.lag_for(&d, 1, None).unwrap();
        assert_eq!(lag, Some(AUTO_LAG));
        assert!(why.unwrap().contains("unknown"));
        // The user's lag wins, silently; the argmax keeps no candidates.
        let a = args(None, Some(3));
        assert_eq!(a.lag_for(&d, 256, Some(100_000)).unwrap(), (Some(3), None));
        let a = args(Some(DecodeKind::Argmax), None);
        let d = a.decode().unwrap();
        assert_eq!(d.offline_candidate_bytes(256, 100_000), 0);
        assert_eq!(a.lag_for(&d, 256, None).unwrap(), (None, None));
        // A lag with the argmax is refused.
        let e = args(Some(DecodeKind::Argmax), Some(2)).lag().unwrap_err();
        assert!(e.to_string().contains("--decode argmax"), "{e}");
    }
}
