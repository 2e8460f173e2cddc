//! `pointst3r report`: bundles side by side on a dataset (and the hidden per-bundle worker).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use pointst3r::io::{self};
use pointst3r::{Bundle, Network};

use super::{bar, cpu_name};

#[derive(Args)]
pub struct ReportArgs {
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
    /// Leave out the 3D columns on a dataset with 3D ground truth (they run each bundle's
    /// pointmap graph too, about doubling the scoring time).
    #[arg(long)]
    no_3d: bool,
}

#[derive(Args)]
pub struct ReportWorkerArgs {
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
    #[arg(long = "3d")]
    three_d: bool,
}

pub fn cmd_report(a: ReportArgs) -> Result<()> {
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
    let three_d = !a.no_3d
        && report::has_3d_truth(&a.dataset)
            .with_context(|| format!("opening dataset {}", a.dataset.display()))?;
    if three_d {
        eprintln!(
            "{} has 3D ground truth: the 3D columns run each bundle's pointmap graph too \
             (--no-3d leaves them out)",
            a.dataset.display()
        );
    }
    let exe = std::env::current_exe().context("locating the pointst3r executable")?;
    let pb = bar(a.models.len() as u64, "bundles");
    let mut rows: Vec<BundleRow> = Vec::new();
    for (i, m) in a.models.iter().enumerate() {
        pb.set_message(m.display().to_string());
        let json = work.join(format!("{i}.json"));
        let preds = work.join(format!("{i}.npz"));
        let mut cmd = std::process::Command::new(&exe);
        if three_d {
            cmd.arg("report-worker").arg("--3d");
        } else {
            cmd.arg("report-worker");
        }
        let status = cmd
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
    io::write_atomic(&outputs[0], md.as_bytes())
        .with_context(|| format!("writing {}", outputs[0].display()))?;
    io::write_atomic(&outputs[1], serde_json::to_string_pretty(&json)?.as_bytes())
        .with_context(|| format!("writing {}", outputs[1].display()))?;
    io::write_atomic(&outputs[2], svg.as_bytes())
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

pub fn cmd_report_worker(a: ReportWorkerArgs) -> Result<()> {
    let row = pointst3r::report::run_worker(
        &a.dataset,
        &a.model,
        &a.predictions,
        a.threads,
        a.latency_frames,
        a.three_d,
        &mut |m| eprintln!("  {}: {m}", a.model.display()),
    )?;
    io::write_atomic(&a.json, serde_json::to_string_pretty(&row)?.as_bytes())
        .with_context(|| format!("writing {}", a.json.display()))?;
    Ok(())
}
