//! The graph rewrites: fp16 storage, int8 weight storage and dynamic int8 matmuls.
//!
//! Every rewrite emits standard ONNX (opset 17 ops), so a quantised graph runs under any ONNX
//! runtime; the pointst3r runtime folds the weight-side subgraphs at load and fuses the
//! activation-side patterns (`src/runtime/optimize.rs`).

use std::collections::{HashMap, HashSet};

use half::f16;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, ModelProto,
    NodeProto, TensorProto,
};

use crate::onnx_io::{f16_tensor, f32_tensor, f32_values, i64_tensor, i8_tensor};
use crate::{Error, Precision, Result};

/// Largest magnitude of an f16.
const F16_MAX: f32 = 65504.0;

/// How a graph is quantised.
#[derive(Clone, Debug)]
pub struct GraphOptions {
    pub precision: Precision,
    /// Nodes whose name contains one of these stay f32 (weights and compute).
    pub keep_float: Vec<String>,
    /// Match `keep_float` against whole node names instead of substrings.
    pub keep_exact: bool,
    /// Dynamic activation scales per token (row) instead of per tensor.
    pub per_token: bool,
}

/// What became of one weighted layer.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerPrecision {
    /// The node's name in the source graph.
    pub node: String,
    /// Its op type (`MatMul`, `Conv`, ...).
    pub op: String,
    /// The weight's shape.
    pub weight_shape: Vec<i64>,
    /// `fp32`, `fp16`, `int8-weights` (int8 storage, f32 compute) or `int8` (int8 compute).
    pub precision: String,
}

/// The weighted layers of a graph (MatMul / Conv / ConvTranspose / Gemm with a constant
/// weight), in node order.
pub fn weighted_layers(graph: &GraphProto) -> Vec<(usize, String, Vec<i64>)> {
    let inits: HashMap<&str, &TensorProto> = graph
        .initializer
        .iter()
        .map(|t| (t.name.as_str(), t))
        .collect();
    graph
        .node
        .iter()
        .enumerate()
        .filter(|(_, n)| {
            matches!(
                n.op_type.as_str(),
                "MatMul" | "Conv" | "ConvTranspose" | "Gemm"
            )
        })
        .filter_map(|(i, n)| {
            let w = inits.get(n.input.get(1)?.as_str())?;
            (w.data_type == DataType::Float as i32 && w.dims.len() >= 2)
                .then(|| (i, n.name.clone(), w.dims.clone()))
        })
        .collect()
}

/// Rewrites `model` in place to `opts.precision`; returns the precision of every weighted layer.
pub fn quantize_model(model: &mut ModelProto, opts: &GraphOptions) -> Result<Vec<LayerPrecision>> {
    let opset = model
        .opset_import
        .iter()
        .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map(|o| o.version)
        .unwrap_or(0);
    let graph = model
        .graph
        .as_mut()
        .ok_or_else(|| Error::Invalid("the model has no graph".into()))?;
    let constants = dedupe_constants(graph);
    let layers = match opts.precision {
        Precision::Fp32 => weighted_layers(graph)
            .into_iter()
            .map(|(i, name, dims)| LayerPrecision {
                node: name,
                op: graph.node[i].op_type.clone(),
                weight_shape: dims,
                precision: "fp32".into(),
            })
            .collect(),
        Precision::Fp16 => to_fp16(graph, opts, &constants),
        Precision::Int8Weights => to_int8(graph, opts, false, opset)?,
        Precision::Int8 => to_int8(graph, opts, true, opset)?,
    };
    drop_unused_initializers(graph);
    Ok(layers)
}

fn keep(opts: &GraphOptions, node: &str) -> bool {
    if opts.keep_exact {
        opts.keep_float.iter().any(|k| node == k)
    } else {
        opts.keep_float.iter().any(|k| node.contains(k.as_str()))
    }
}

fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn node(
    op: &str,
    name: &str,
    inputs: &[&str],
    outputs: &[&str],
    attrs: Vec<AttributeProto>,
) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

/// fp16 storage: every f32 initialiser of 16 values or more becomes f16 (clipped to
/// +-65504) with a `Cast` to f32 in front of its users. Compute stays f32 (LayerNorm and
/// Softmax included); the runtime folds the casts at load.
fn to_fp16(
    graph: &mut GraphProto,
    opts: &GraphOptions,
    constants: &HashSet<String>,
) -> Vec<LayerPrecision> {
    let layers = weighted_layers(graph);
    // Kept f32: weights of --keep-float layers, and the graph's own constants (RoPE tables,
    // interpolation matrices: small once deduplicated).
    let kept: HashSet<String> = layers
        .iter()
        .filter(|(_, name, _)| keep(opts, name))
        .map(|(i, _, _)| graph.node[*i].input[1].clone())
        .chain(constants.iter().cloned())
        .collect();
    let mut casts = Vec::new();
    for t in &mut graph.initializer {
        if kept.contains(&t.name) || t.dims.iter().product::<i64>() < 16 {
            continue;
        }
        let Some(v) = f32_values(t) else { continue };
        let h: Vec<f16> = v
            .iter()
            .map(|x| f16::from_f32(x.clamp(-F16_MAX, F16_MAX)))
            .collect();
        let name = t.name.clone();
        let stored = format!("{name}.f16");
        *t = f16_tensor(&stored, &t.dims.clone(), &h);
        casts.push(node(
            "Cast",
            &format!("{name}.cast"),
            &[&stored],
            &[&name],
            vec![attr_int("to", DataType::Float as i64)],
        ));
    }
    graph.node.splice(0..0, casts);
    layers
        .into_iter()
        .map(|(i, name, dims)| LayerPrecision {
            precision: if keep(opts, &name) { "fp32" } else { "fp16" }.into(),
            op: graph.node[i].op_type.clone(),
            node: name,
            weight_shape: dims,
        })
        .collect()
}

/// Symmetric int8 with one scale per slice along `axis` of `w` (shape `dims`): the values
/// and the scales (max |w| / 127; 1 for an all-zero slice).
pub fn quantize_per_axis(w: &[f32], dims: &[i64], axis: usize) -> (Vec<i8>, Vec<f32>) {
    let dims: Vec<usize> = dims.iter().map(|&d| d as usize).collect();
    let n = dims[axis];
    let inner: usize = dims[axis + 1..].iter().product();
    let mut amax = vec![0f32; n];
    for (i, v) in w.iter().enumerate() {
        let c = (i / inner) % n;
        amax[c] = amax[c].max(v.abs());
    }
    let scale: Vec<f32> = amax
        .iter()
        .map(|&m| if m > 0.0 { m / 127.0 } else { 1.0 })
        .collect();
    let q = w
        .iter()
        .enumerate()
        .map(|(i, v)| (v / scale[(i / inner) % n]).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (q, scale)
}

/// Output channels of a rank-2 MatMul weight `[K, N]` padded to this when N is a multiple of
/// 512: int8 matmul outputs whose row stride is a multiple of 2 KiB run into cache-set
/// conflicts in tract's int8 kernels' stores (192x256x1024: 1.17 ms, vs 0.27 ms at N=1008
/// and 0.34 ms at N=1040; `examples/profile_graph.rs`, one thread, AVX-512 Xeon).
fn padded_n(n: i64) -> i64 {
    if n % 512 == 0 {
        n + 16
    } else {
        n
    }
}

/// int8: constant MatMul weights `[K, N]` int8 per output channel and, when `compute`, the
/// matmul itself in int8 (dynamic symmetric activation scales, `MatMulInteger`, rescale in
/// f32); Conv / ConvTranspose / Gemm weights and (without `compute`) MatMul weights int8 in
/// storage only (`Cast` + `Mul` by the per-channel scale, folded by the runtime at load).
fn to_int8(
    graph: &mut GraphProto,
    opts: &GraphOptions,
    compute: bool,
    opset: i64,
) -> Result<Vec<LayerPrecision>> {
    let layers = weighted_layers(graph);
    let users: HashMap<String, usize> =
        graph
            .node
            .iter()
            .flat_map(|n| n.input.iter())
            .fold(HashMap::new(), |mut m, i| {
                *m.entry(i.clone()).or_default() += 1;
                m
            });
    let inits: HashMap<String, usize> = graph
        .initializer
        .iter()
        .enumerate()
        .map(|(i, t)| (t.name.clone(), i))
        .collect();
    let mut new_inits: Vec<TensorProto> = Vec::new();
    let mut front: Vec<NodeProto> = Vec::new();
    let mut replace: HashMap<usize, Vec<NodeProto>> = HashMap::new();
    let mut stored: HashSet<String> = HashSet::new();
    let mut report = Vec::new();
    let mut shared_consts = false;
    for (i, name, dims) in layers {
        let n = graph.node[i].clone();
        let op = n.op_type.clone();
        let wname = n.input[1].clone();
        let w = f32_values(&graph.initializer[inits[&wname]]).ok_or_else(|| {
            Error::Invalid(format!(
                "initializer `{wname}` of node `{name}`: not f32 data"
            ))
        })?;
        let prec;
        if keep(opts, &name) {
            prec = "fp32";
        } else if compute && op == "MatMul" && dims.len() == 2 && users[&wname] == 1 {
            prec = "int8";
            shared_consts = true;
            let (k, nn) = (dims[0], dims[1]);
            let np = padded_n(nn);
            let mut wp = vec![0f32; (k * np) as usize];
            for r in 0..k as usize {
                wp[r * np as usize..r * np as usize + nn as usize]
                    .copy_from_slice(&w[r * nn as usize..(r + 1) * nn as usize]);
            }
            let (q, s) = quantize_per_axis(&wp, &[k, np], 1);
            let p = n.output[0].clone();
            let t = |s: &str| format!("{p}.q.{s}");
            new_inits.push(i8_tensor(&t("w"), &[k, np], &q));
            new_inits.push(f32_tensor(&t("ws"), &[np], &s));
            let x = n.input[0].as_str();
            let mut nodes = vec![node("Abs", &t("abs"), &[x], &[&t("abs")], vec![])];
            let axes = if opts.per_token { vec![-1] } else { vec![] };
            if opset >= 18 {
                let mut inputs = vec![t("abs")];
                if !axes.is_empty() {
                    new_inits.push(i64_tensor(&t("axes"), &[1], &axes));
                    inputs.push(t("axes"));
                }
                let inputs: Vec<&str> = inputs.iter().map(|s| s.as_str()).collect();
                nodes.push(node(
                    "ReduceMax",
                    &t("amax"),
                    &inputs,
                    &[&t("amax")],
                    vec![attr_int("keepdims", 1)],
                ));
            } else {
                let mut attrs = vec![attr_int("keepdims", 1)];
                if !axes.is_empty() {
                    attrs.push(attr_ints("axes", &axes));
                }
                nodes.push(node(
                    "ReduceMax",
                    &t("amax"),
                    &[&t("abs")],
                    &[&t("amax")],
                    attrs,
                ));
            }
            nodes.extend([
                node(
                    "Max",
                    &t("amax_eps"),
                    &[&t("amax"), "pointst3r.q.eps"],
                    &[&t("amax_eps")],
                    vec![],
                ),
                node(
                    "Div",
                    &t("scale"),
                    &[&t("amax_eps"), "pointst3r.q.127"],
                    &[&t("scale")],
                    vec![],
                ),
                node("Div", &t("xs"), &[x, &t("scale")], &[&t("xs")], vec![]),
                node("Round", &t("xr"), &[&t("xs")], &[&t("xr")], vec![]),
                node(
                    "Cast",
                    &t("xq"),
                    &[&t("xr")],
                    &[&t("xq")],
                    vec![attr_int("to", DataType::Int8 as i64)],
                ),
                node(
                    "MatMulInteger",
                    &t("acc"),
                    &[&t("xq"), &t("w")],
                    &[&t("acc")],
                    vec![],
                ),
                node(
                    "Cast",
                    &t("accf"),
                    &[&t("acc")],
                    &[&t("accf")],
                    vec![attr_int("to", DataType::Float as i64)],
                ),
                node(
                    "Mul",
                    &t("yw"),
                    &[&t("accf"), &t("ws")],
                    &[&t("yw")],
                    vec![],
                ),
            ]);
            let mut last = t("yw");
            if np != nn {
                new_inits.push(i64_tensor(&t("starts"), &[1], &[0]));
                new_inits.push(i64_tensor(&t("ends"), &[1], &[nn]));
                new_inits.push(i64_tensor(&t("axes_n"), &[1], &[-1]));
                nodes.push(node(
                    "Slice",
                    &t("slice"),
                    &[&last, &t("starts"), &t("ends"), &t("axes_n")],
                    &[&t("ys")],
                    vec![],
                ));
                last = t("ys");
            }
            nodes.push(node("Mul", &t("y"), &[&last, &t("scale")], &[&p], vec![]));
            replace.insert(i, nodes);
        } else {
            prec = "int8-weights";
            if stored.insert(wname.clone()) {
                // Per output channel: axis 1 of a MatMul [K, N] weight (or Gemm without
                // transB), axis 0 of Conv [O, I, ...] / ConvTranspose [I, O, ...] (any axis is
                // exact storage-wise; axis 0 follows the channels).
                let axis = if op == "MatMul" { dims.len() - 1 } else { 0 };
                let (q, s) = quantize_per_axis(&w, &dims, axis);
                let mut sdims = vec![1i64; dims.len()];
                sdims[axis] = dims[axis];
                let qn = format!("{wname}.q8");
                let sn = format!("{wname}.q8scale");
                new_inits.push(i8_tensor(&qn, &dims, &q));
                new_inits.push(f32_tensor(&sn, &sdims, &s));
                front.push(node(
                    "Cast",
                    &format!("{wname}.q8cast"),
                    &[&qn],
                    &[&format!("{wname}.q8f")],
                    vec![attr_int("to", DataType::Float as i64)],
                ));
                front.push(node(
                    "Mul",
                    &format!("{wname}.q8mul"),
                    &[&format!("{wname}.q8f"), &sn],
                    &[&wname],
                    vec![],
                ));
            }
        }
        report.push(LayerPrecision {
            node: name,
            op,
            weight_shape: dims,
            precision: prec.into(),
        });
    }
    // The storage-quantised weights are now computed by the front nodes: drop the f32 ones.
    graph.initializer.retain(|t| !stored.contains(&t.name));
    if shared_consts {
        new_inits.push(f32_tensor("pointst3r.q.eps", &[], &[1e-12]));
        new_inits.push(f32_tensor("pointst3r.q.127", &[], &[127.0]));
    }
    graph.initializer.extend(new_inits);
    let old = std::mem::take(&mut graph.node);
    let mut nodes = front;
    for (i, n) in old.into_iter().enumerate() {
        match replace.remove(&i) {
            Some(r) => nodes.extend(r),
            None => nodes.push(n),
        }
    }
    graph.node = nodes;
    Ok(report)
}

/// `Constant` nodes of 1 KiB or more become initialisers, and initialisers with identical
/// contents (type, shape, bytes) are merged into the first (the export repeats each RoPE
/// table in every attention block: 88 copies of 48 KiB in the small bundle). Returns the
/// names of the initialisers that came from `Constant` nodes.
fn dedupe_constants(graph: &mut GraphProto) -> HashSet<String> {
    let mut from_constants = HashSet::new();
    let mut moved = Vec::new();
    graph.node.retain(|n| {
        if n.op_type == "Constant"
            && n.output.len() == 1
            && n.attribute.len() == 1
            && n.attribute[0].name == "value"
        {
            if let Some(t) = &n.attribute[0].t {
                if t.raw_data.len() >= 1024 {
                    let mut t = t.clone();
                    t.name = n.output[0].clone();
                    from_constants.insert(t.name.clone());
                    moved.push(t);
                    return false;
                }
            }
        }
        true
    });
    graph.initializer.extend(moved);
    let mut first: HashMap<(i32, Vec<i64>, &[u8]), String> = HashMap::new();
    let mut rename: HashMap<String, String> = HashMap::new();
    for t in &graph.initializer {
        if t.raw_data.len() < 1024 {
            continue;
        }
        match first.entry((t.data_type, t.dims.clone(), t.raw_data.as_slice())) {
            std::collections::hash_map::Entry::Occupied(e) => {
                rename.insert(t.name.clone(), e.get().clone());
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(t.name.clone());
            }
        }
    }
    drop(first);
    for n in &mut graph.node {
        for i in &mut n.input {
            if let Some(r) = rename.get(i) {
                *i = r.clone();
            }
        }
    }
    graph.initializer.retain(|t| !rename.contains_key(&t.name));
    from_constants.retain(|n| !rename.contains_key(n));
    from_constants
}

fn drop_unused_initializers(graph: &mut GraphProto) {
    let used: HashSet<&str> = graph
        .node
        .iter()
        .flat_map(|n| n.input.iter().map(|s| s.as_str()))
        .chain(graph.output.iter().map(|o| o.name.as_str()))
        .collect();
    let keep: Vec<bool> = graph
        .initializer
        .iter()
        .map(|t| used.contains(t.name.as_str()))
        .collect();
    let mut it = keep.iter();
    graph.initializer.retain(|_| *it.next().unwrap());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_axis_scales_on_a_hand_case() {
        // [K=2, N=3], per column (axis 1).
        let w = [1.0, -2.0, 0.0, -0.5, 4.0, 0.0];
        let (q, s) = quantize_per_axis(&w, &[2, 3], 1);
        assert_eq!(s, vec![1.0 / 127.0, 4.0 / 127.0, 1.0]);
        assert_eq!(q, vec![127, -64, 0, -64, 127, 0]);
        // Per row (axis 0).
        let (q, s) = quantize_per_axis(&w, &[2, 3], 0);
        assert_eq!(s, vec![2.0 / 127.0, 4.0 / 127.0]);
        assert_eq!(q, vec![64, -127, 0, -16, 127, 0]);
    }

    #[test]
    fn padding_only_on_multiples_of_512() {
        assert_eq!(padded_n(1024), 1040);
        assert_eq!(padded_n(512), 528);
        assert_eq!(padded_n(384), 384);
        assert_eq!(padded_n(256), 256);
    }
}
