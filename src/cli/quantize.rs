//! `pointst3r quantize`: fp16 / int8 / int8-weights variants of an fp32 bundle.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use pointst3r::data::{self, Format};
use pointst3r::eval;
use pointst3r::metrics::QueryMode;
use pointst3r::{Bundle, ModelTracker, Network, TrackerOptions};

use super::{bar, warn_if_slow};

#[derive(Args)]
pub struct QuantizeArgs {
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

pub fn cmd_quantize(a: QuantizeArgs) -> Result<()> {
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
