//! Calibration for `pointst3r quantize --calibrate`: how much each int8 layer alone moves the
//! descriptors on real frame pairs (per-layer sensitivity), and the mixed precision that keeps
//! the most sensitive layers in float within a delta_avg budget.

use std::path::Path;

use image::RgbImage;
use pointst3r_quantize::{onnx_io, passes, GraphOptions, Precision};
use tract_onnx::prelude::*;

use crate::data::{self, Format};
use crate::error::{Error, Result};
use crate::runtime::{optimize, Bundle, Network};

/// One layer's sensitivity: the descriptors with only this layer in int8, against fp32.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LayerSensitivity {
    pub graph: String,
    pub node: String,
    /// Mean cosine between its descriptors and fp32's over every pixel of the pairs.
    pub cosine: f64,
}

/// `pairs` frame pairs from `dataset`: video `k % videos`, query frame 0, target frames spread
/// through the video.
pub fn calibration_pairs(dataset: &Path, pairs: usize) -> Result<Vec<(RgbImage, RgbImage)>> {
    let ds = data::open(dataset, Format::Auto)?;
    if ds.is_empty() {
        return Err(Error::format(
            dataset,
            "the calibration dataset has no videos",
        ));
    }
    let mut out = Vec::new();
    for k in 0..pairs {
        let v = ds.video(k % ds.len())?;
        let t = v.num_frames();
        let round = k / ds.len();
        let target = (t - 1) * (round % 4 + 1) / 4;
        out.push((
            v.frames.get(0, ds.path())?,
            v.frames.get(target.max(1).min(t - 1), ds.path())?,
        ));
    }
    Ok(out)
}

type Plan = std::sync::Arc<TypedSimplePlan>;

fn tract_err(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("{what}: {e}"))
}

fn plan(proto: &tract_onnx::pb::ModelProto, shapes: &[Vec<usize>]) -> Result<Plan> {
    let mut m = tract_onnx::onnx()
        .model_for_proto_model(proto)
        .map_err(|e| tract_err("parsing a calibration graph", e))?;
    for (i, s) in shapes.iter().enumerate() {
        m = m
            .with_input_fact(i, f32::fact(s.clone()).into())
            .map_err(|e| tract_err("calibration input", e))?;
    }
    optimize::optimize(m, crate::runtime::ops::int8linear::Int8Policy::FromEnv)
        .and_then(|m| m.into_runnable())
        .map_err(|e| tract_err("optimising a calibration graph", e))
}

fn run(p: &Plan, inputs: TVec<TValue>) -> Result<TVec<TValue>> {
    p.run(inputs)
        .map_err(|e| tract_err("running a calibration graph", e))
}

fn f32s(v: &TValue) -> Result<Vec<f32>> {
    Ok(v.to_plain_array_view::<f32>()
        .map_err(|e| tract_err("reading an output", e))?
        .iter()
        .copied()
        .collect())
}

/// Sum and count of the cosines between corresponding `c`-dimensional descriptors of `a` and
/// `b` (flat `[pixels, c]`).
pub fn cosine_sum(a: &[f32], b: &[f32], c: usize) -> (f64, usize) {
    let mut sum = 0.0;
    let mut n = 0;
    for (x, y) in a.chunks_exact(c).zip(b.chunks_exact(c)) {
        let dot: f64 = x
            .iter()
            .zip(y)
            .map(|(p, q)| f64::from(*p) * f64::from(*q))
            .sum();
        let nx: f64 = x.iter().map(|p| f64::from(*p).powi(2)).sum::<f64>().sqrt();
        let ny: f64 = y.iter().map(|p| f64::from(*p).powi(2)).sum::<f64>().sqrt();
        sum += dot / (nx * ny).max(1e-12);
        n += 1;
    }
    (sum, n)
}

/// Per-layer int8 sensitivity of `bundle` (an fp32 bundle) on `pairs`: for every layer the
/// int8 quantizer would compute in int8, the graph with only that layer in int8 runs on the
/// pairs and its descriptors are compared with fp32's. Sorted most sensitive first. `limit`
/// (when not 0) measures only the first that many layers of each graph.
pub fn layer_sensitivity(
    bundle: &Bundle,
    pairs: &[(RgbImage, RgbImage)],
    per_token: bool,
    limit: usize,
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<Vec<LayerSensitivity>> {
    let net = Network::load(bundle)?;
    let m = bundle.manifest();
    let spec = |g: &str| {
        m.graphs.get(g).ok_or_else(|| {
            Error::field(bundle.manifest_path(), "graphs", format!("no `{g}` graph"))
        })
    };
    let (es, ds) = (spec("encoder")?, spec("decoder")?);
    let eshape = vec![es.inputs[0].shape.clone()];
    let dshapes: Vec<Vec<usize>> = ds.inputs.iter().map(|t| t.shape.clone()).collect();
    let pos = |n: &str| ds.outputs.iter().position(|t| t.name == n);
    let (i1, i2) = (pos("desc1").unwrap_or(0), pos("desc2").unwrap_or(1));
    let c = net.desc_dim();
    let load = |g: &str| -> Result<tract_onnx::pb::ModelProto> {
        Ok(onnx_io::load(&bundle.dir().join(&spec(g)?.file))?)
    };
    let (eproto, dproto) = (load("encoder")?, load("decoder")?);
    let (enc32, dec32) = (plan(&eproto, &eshape)?, plan(&dproto, &dshapes)?);
    let images: Vec<(TValue, TValue)> = pairs
        .iter()
        .map(|(a, b)| {
            (
                net.preprocess(a).into_tvalue(),
                net.preprocess(b).into_tvalue(),
            )
        })
        .collect();
    let encode = |p: &Plan| -> Result<Vec<(TValue, TValue)>> {
        images
            .iter()
            .map(|(a, b)| {
                Ok((
                    run(p, tvec!(a.clone()))?.remove(0),
                    run(p, tvec!(b.clone()))?.remove(0),
                ))
            })
            .collect()
    };
    let decode = |p: &Plan, toks: &[(TValue, TValue)]| -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
        toks.iter()
            .map(|(a, b)| {
                let o = run(p, tvec!(a.clone(), b.clone()))?;
                Ok((f32s(&o[i1])?, f32s(&o[i2])?))
            })
            .collect()
    };
    let tok32 = encode(&enc32)?;
    let ref_desc = decode(&dec32, &tok32)?;
    let score = |d: &[(Vec<f32>, Vec<f32>)]| {
        let (mut s, mut n) = (0.0, 0);
        for ((a1, a2), (b1, b2)) in d.iter().zip(&ref_desc) {
            for (x, y) in [(a1, b1), (a2, b2)] {
                let (ss, nn) = cosine_sum(x, y, c);
                s += ss;
                n += nn;
            }
        }
        s / n.max(1) as f64
    };
    // The layers the int8 pass computes in int8, per graph.
    let int8_layers = |proto: &tract_onnx::pb::ModelProto| -> Result<Vec<String>> {
        let mut p = proto.clone();
        let opts = GraphOptions {
            precision: Precision::Int8,
            keep_float: vec![],
            keep_exact: true,
            per_token,
        };
        Ok(passes::quantize_model(&mut p, &opts)?
            .into_iter()
            .filter(|l| l.precision == "int8")
            .map(|l| l.node)
            .collect())
    };
    let (mut elayers, mut dlayers) = (int8_layers(&eproto)?, int8_layers(&dproto)?);
    if limit > 0 {
        elayers.truncate(limit);
        dlayers.truncate(limit);
    }
    let total = elayers.len() + dlayers.len();
    let mut out = Vec::new();
    let mut done = 0;
    for (graph, proto, layers) in [
        ("encoder", &eproto, &elayers),
        ("decoder", &dproto, &dlayers),
    ] {
        let all = int8_layers(proto)?;
        for node in layers.iter() {
            progress(done, total, node);
            let mut p = proto.clone();
            let opts = GraphOptions {
                precision: Precision::Int8,
                keep_float: all.iter().filter(|l| *l != node).cloned().collect(),
                keep_exact: true,
                per_token,
            };
            passes::quantize_model(&mut p, &opts)?;
            let cosine = if graph == "encoder" {
                let e = plan(&p, &eshape)?;
                score(&decode(&dec32, &encode(&e)?)?)
            } else {
                let d = plan(&p, &dshapes)?;
                score(&decode(&d, &tok32)?)
            };
            out.push(LayerSensitivity {
                graph: graph.into(),
                node: node.clone(),
                cosine,
            });
            done += 1;
        }
    }
    progress(total, total, "");
    out.sort_by(|a, b| a.cosine.total_cmp(&b.cosine));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_sum_hand_case() {
        // Two 2-d descriptors: identical (cos 1) and orthogonal (cos 0).
        let (s, n) = cosine_sum(&[1.0, 0.0, 0.0, 2.0], &[3.0, 0.0, 1.0, 0.0], 2);
        assert_eq!(n, 2);
        assert!((s - 1.0).abs() < 1e-12);
    }
}
