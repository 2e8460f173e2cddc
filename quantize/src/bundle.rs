//! Quantising a whole bundle: every graph, `model.json` and a model card.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::onnx_io::{self, write_new};
use crate::passes::{quantize_model, GraphOptions, LayerPrecision};
use crate::{Error, Precision, Result};

/// What to write.
#[derive(Clone, Debug)]
pub struct BundleOptions {
    pub precision: Precision,
    pub keep_float: Vec<String>,
    /// Match `keep_float` against whole node names instead of substrings.
    pub keep_exact: bool,
    pub per_token: bool,
    /// Calibration results to record (`quantization.calibration` in model.json) and a
    /// markdown section for the model card.
    pub calibration: Option<(serde_json::Value, String)>,
    /// The new bundle's name (default: the source's with its precision suffix replaced).
    pub name: Option<String>,
}

/// What was written.
#[derive(Clone, Debug)]
pub struct BundleReport {
    pub out: PathBuf,
    pub name: String,
    /// Per graph: its layers' precisions.
    pub graphs: Vec<(String, Vec<LayerPrecision>)>,
    /// Bytes of every file listed in the source and the new `model.json`.
    pub bytes_in: u64,
    pub bytes_out: u64,
}

fn sha256_file(path: &Path) -> Result<(String, u64)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let hash = Sha256::digest(&bytes);
    let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
    Ok((hex, bytes.len() as u64))
}

/// Reads the bundle in `src`, writes the `opts.precision` variant to `out` (which must not
/// exist, or be an empty folder: nothing is overwritten).
pub fn quantize_bundle(src: &Path, out: &Path, opts: &BundleOptions) -> Result<BundleReport> {
    let mpath = src.join("model.json");
    let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
    let mut manifest: Value = serde_json::from_str(&text)
        .map_err(|e| Error::format(&mpath, format!("invalid model.json: {e}")))?;
    let src_precision = manifest["precision"].as_str().unwrap_or("").to_string();
    if src_precision != "fp32" {
        return Err(Error::field(
            &mpath,
            "precision",
            format!("`{src_precision}`: the quantizer starts from an fp32 bundle"),
        ));
    }
    if out.exists() {
        let empty = std::fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .next()
            .is_none();
        if !empty {
            let interrupted = !out.join("model.json").exists()
                && std::fs::read_dir(out)
                    .map_err(|e| Error::io(out, e))?
                    .filter_map(|e| e.ok())
                    .any(|e| e.file_name().to_string_lossy().ends_with(".onnx"));
            return Err(Error::Invalid(if interrupted {
                format!(
                    "{}: holds ONNX files but no model.json: an interrupted quantize run \
                     (remove the folder and run again); the quantizer never overwrites",
                    out.display()
                )
            } else {
                format!(
                    "{}: exists and is not empty; the quantizer never overwrites (choose a new --out)",
                    out.display()
                )
            }));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let graphs = manifest["graphs"]
        .as_object()
        .ok_or_else(|| Error::field(&mpath, "graphs", "not an object"))?
        .clone();
    let bytes_in: u64 = manifest["files"]
        .as_object()
        .map(|f| f.values().filter_map(|v| v["bytes"].as_u64()).sum())
        .unwrap_or(0);
    let gopts = GraphOptions {
        precision: opts.precision,
        keep_float: opts.keep_float.clone(),
        keep_exact: opts.keep_exact,
        per_token: opts.per_token,
    };
    let mut files = serde_json::Map::new();
    let mut report = Vec::new();
    for (gname, spec) in &graphs {
        let file = spec["file"]
            .as_str()
            .ok_or_else(|| Error::field(&mpath, &format!("graphs.{gname}.file"), "missing"))?;
        let stem = file.strip_suffix(".onnx").ok_or_else(|| {
            Error::field(
                &mpath,
                &format!("graphs.{gname}.file"),
                format!("`{file}` is not a .onnx file"),
            )
        })?;
        let mut model = onnx_io::load(&src.join(file))?;
        let layers = quantize_model(&mut model, &gopts).map_err(|e| match e {
            Error::Invalid(m) => Error::format(src.join(file), m),
            e => e,
        })?;
        let written = onnx_io::save(&model, out, stem)?;
        let data = written.get(1).cloned();
        manifest["graphs"][gname]["data"] = data.map(Value::String).unwrap_or(Value::Null);
        for f in &written {
            let (sha, bytes) = sha256_file(&out.join(f))?;
            files.insert(f.clone(), json!({"sha256": sha, "bytes": bytes}));
        }
        report.push((gname.clone(), layers));
    }
    let src_name = manifest["name"].as_str().unwrap_or("model").to_string();
    let name = opts.name.clone().unwrap_or_else(|| {
        let base = src_name.strip_suffix("-fp32").unwrap_or(&src_name);
        format!("{base}-{}", opts.precision.as_str())
    });
    let bytes_out: u64 = files.values().filter_map(|v| v["bytes"].as_u64()).sum();
    manifest["name"] = json!(name);
    manifest["precision"] = json!(opts.precision.as_str());
    manifest["files"] = Value::Object(files);
    let layer_json: Value = report
        .iter()
        .map(|(g, layers)| {
            (
                g.clone(),
                layers
                    .iter()
                    .map(|l| json!({"node": l.node, "op": l.op, "weight_shape": l.weight_shape, "precision": l.precision}))
                    .collect::<Value>(),
            )
        })
        .collect::<serde_json::Map<_, _>>()
        .into();
    manifest["quantization"] = json!({
        "from": src_name,
        "precision": opts.precision.as_str(),
        "weights": match opts.precision {
            Precision::Fp16 => "f16 storage, f32 compute",
            Precision::Fp32 => "f32",
            _ => "int8, symmetric, one scale per output channel",
        },
        "activations": match opts.precision {
            Precision::Int8 => if opts.per_token { "int8 dynamic symmetric, one scale per token" } else { "int8 dynamic symmetric, one scale per tensor" },
            _ => "f32",
        },
        "keep_float": opts.keep_float,
        "layers": layer_json,
    });
    if let Some((c, _)) = &opts.calibration {
        manifest["quantization"]["calibration"] = c.clone();
    }
    let text = serde_json::to_string_pretty(&manifest).expect("serialisable") + "\n";
    let bundle = BundleReport {
        out: out.to_path_buf(),
        name,
        graphs: report,
        bytes_in,
        bytes_out,
    };
    write_new(
        &out.join("README.md"),
        model_card(&bundle, opts, &src_name).as_bytes(),
    )?;
    // model.json last, complete or not at all: a folder without it is not a bundle (an
    // interrupted run is recognised as one by the next).
    let tmp = out.join("model.json.partial");
    write_new(&tmp, text.as_bytes())?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .and_then(|()| std::fs::rename(&tmp, out.join("model.json")))
        .map_err(|e| Error::io(out.join("model.json"), e))?;
    Ok(bundle)
}

fn model_card(r: &BundleReport, opts: &BundleOptions, src: &str) -> String {
    let mut s = format!(
        "# {} ({})\n\nWritten by `pointst3r quantize --to {}` from `{src}`.\n\n",
        r.name,
        opts.precision.as_str(),
        opts.precision.as_str()
    );
    s += &format!(
        "Files: {:.1} MB (the fp32 source: {:.1} MB, {:.2}x).\n\n",
        r.bytes_out as f64 / 1e6,
        r.bytes_in as f64 / 1e6,
        r.bytes_in as f64 / r.bytes_out.max(1) as f64
    );
    s += match opts.precision {
        Precision::Fp16 => "Weights stored as f16 (clipped to +-65504) behind a `Cast`; the runtime folds the casts at load, so compute is f32 (LayerNorm, Softmax included) with no per-run casts.\n\n",
        Precision::Int8Weights => "Weights int8, symmetric, one scale per output channel, behind a `Cast` + `Mul` the runtime folds at load: int8 on disk, f32 compute (for CPUs whose int8 kernels are slow).\n\n",
        Precision::Int8 => "MatMuls with a constant weight computed in int8: weights symmetric per output channel, activations quantised dynamically (symmetric, per token), `MatMulInteger`, then rescaled in f32. Convolutions (the DPT head) int8 in storage, f32 compute. LayerNorm, Softmax, GELU, residual adds and the attention products stay f32.\n\n",
        Precision::Fp32 => "",
    };
    if !opts.keep_float.is_empty() {
        s += &format!(
            "Kept in f32 (`--keep-float`): {}.\n\n",
            opts.keep_float.join(", ")
        );
    }
    s += "| graph | layers | fp32 | fp16 | int8-weights | int8 |\n|---|---|---|---|---|---|\n";
    for (g, layers) in &r.graphs {
        let c = |p: &str| layers.iter().filter(|l| l.precision == p).count();
        s += &format!(
            "| {g} | {} | {} | {} | {} | {} |\n",
            layers.len(),
            c("fp32"),
            c("fp16"),
            c("int8-weights"),
            c("int8")
        );
    }
    s += "\nPer-layer precision: `quantization.layers` in `model.json`; `pointst3r info --model <this folder>`.\n";
    if let Some((_, md)) = &opts.calibration {
        s += "\n";
        s += md;
    }
    s
}
