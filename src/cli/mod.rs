//! The subcommands: one file each, its clap arguments and its body. They call the library;
//! the library never calls them. `main.rs` parses and dispatches.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use pointst3r::data::Format;
use pointst3r::Bundle;

pub mod eval;
pub mod info;
pub mod quantize;
pub mod report;
pub mod show;
pub mod synth;
pub mod track;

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

/// The committed default bundle (the library's [`pointst3r::runtime::bundle::default_dir`]).
pub(crate) fn default_model(precision: Option<&str>) -> Result<PathBuf> {
    Ok(pointst3r::runtime::bundle::default_dir(precision)?)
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
