//! The int8 graphs' activation-side work as two fused ops, swapped in for the standard-ONNX
//! patterns `pointst3r quantize --to int8` writes (`quantize/src/passes.rs`).
//!
//! Per quantised MatMul the graph holds, as standard ops,
//! `Abs -> ReduceMax -> Max(eps) -> Div(127)` (the scale), `Div -> Round -> Cast(int8)` (the
//! quantised activations), `MatMulInteger`, then `Cast(f32) -> Mul(weight scales) [-> Slice]
//! -> Mul(scale)` and usually the layer's bias `Add`. tract runs each of those as its own pass
//! over the activations (about 18 ms of the small decoder's 50, `examples/profile_graph.rs`),
//! more than the int8 matmuls save. [`fuse_dynquant`] replaces the first two chains with
//! [`DynQuant`] and [`fuse_rescale`] the last with [`Rescale`]: one pass each, same arithmetic (true division,
//! round half to even, products in the graph's order).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use crate::runtime::kernels::quant::{quantize_rows, rescale_rows};

/// Symmetric dynamic int8 quantisation of f32 activations: per row of the last axis
/// (`per_token`) or over the whole tensor, `scale = max(max|x|, 1e-12) / 127`,
/// `q = round_half_even(x / scale)`. Outputs `q` (i8, the input's shape) and `scale` (f32,
/// the input's shape with the last axis, or every axis, of size 1).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct DynQuant {
    pub per_token: bool,
}

/// `y[.., t, n] = ((acc[.., t, n] as f32) * wscale[n]) * scale[.., t] (+ bias[n])` for
/// `n < out_n` (the weight may carry padding columns past `out_n`, dropped here).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct Rescale {
    pub out_n: usize,
    pub has_bias: bool,
}

fn plain<'a, T: Datum>(t: &'a TValue, what: &str) -> TractResult<&'a [T]> {
    t.try_as_plain_ram()
        .with_context(|| format!("{what}: not in plain memory"))?
        .as_slice::<T>()
        .with_context(|| format!("{what}: wrong type"))
}

impl Op for DynQuant {
    fn name(&self) -> StaticName {
        "pointst3r.DynQuant".into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("per_token: {}", self.per_token)])
    }
    op_as_typed_op!();
}

impl EvalOp for DynQuant {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        let shape = x.shape().to_vec();
        let k = *shape.last().context("DynQuant on a scalar")?;
        let xs = plain::<f32>(x, "DynQuant input")?;
        let mut q = Tensor::zero::<i8>(&shape)?;
        let sshape = self.scale_shape(&shape);
        let mut s = Tensor::zero::<f32>(&sshape)?;
        {
            let mut qv = q.try_as_plain_ram_mut()?;
            let mut sv = s.try_as_plain_ram_mut()?;
            quantize_rows(
                xs,
                qv.as_slice_mut::<i8>()?,
                k,
                self.per_token,
                sv.as_slice_mut::<f32>()?,
            );
        }
        Ok(tvec!(q.into_tvalue(), s.into_tvalue()))
    }
}

impl DynQuant {
    fn scale_shape<D: Clone + From<usize>>(&self, shape: &[D]) -> Vec<D> {
        let mut s: Vec<D> = vec![D::from(1); shape.len()];
        if self.per_token {
            s[..shape.len() - 1].clone_from_slice(&shape[..shape.len() - 1]);
        }
        s
    }
}

impl TypedOp for DynQuant {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let x = inputs[0];
        ensure!(
            x.datum_type == f32::datum_type() && x.rank() >= 1,
            "DynQuant wants f32 of rank >= 1"
        );
        let dims: Vec<TDim> = x.shape.iter().cloned().collect();
        Ok(tvec!(
            i8::fact(dims.clone()),
            f32::fact(self.scale_shape(&dims))
        ))
    }
}

impl Op for Rescale {
    fn name(&self) -> StaticName {
        "pointst3r.Rescale".into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "out_n: {}, bias: {}",
            self.out_n, self.has_bias
        )])
    }
    op_as_typed_op!();
}

impl EvalOp for Rescale {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let acc = &inputs[0];
        let mut shape = acc.shape().to_vec();
        let np = *shape.last().context("Rescale on a scalar")?;
        let n = self.out_n;
        *shape.last_mut().unwrap() = n;
        let accs = plain::<i32>(acc, "Rescale accumulators")?;
        let ws = plain::<f32>(&inputs[1], "Rescale weight scales")?;
        let scales = plain::<f32>(&inputs[2], "Rescale activation scales")?;
        let bias = if self.has_bias {
            Some(plain::<f32>(&inputs[3], "Rescale bias")?)
        } else {
            None
        };
        let rows = accs.len() / np.max(1);
        ensure!(
            ws.len() >= n && (scales.len() == 1 || scales.len() == rows),
            "Rescale: inconsistent inputs"
        );
        ensure!(bias.is_none_or(|b| b.len() == n), "Rescale: bias length");
        let mut y = Tensor::zero::<f32>(&shape)?;
        {
            let mut yv = y.try_as_plain_ram_mut()?;
            rescale_rows(accs, np, ws, scales, bias, yv.as_slice_mut::<f32>()?, n);
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for Rescale {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let mut dims: Vec<TDim> = inputs[0].shape.iter().cloned().collect();
        *dims.last_mut().context("Rescale on a scalar")? = self.out_n.into();
        Ok(tvec!(f32::fact(dims)))
    }
}

/// The `.q.acc` prefixes of the quantised MatMuls of `model`.
fn int8_prefixes(model: &TypedModel) -> Vec<String> {
    model
        .nodes
        .iter()
        .filter_map(|n| n.name.strip_suffix(".q.acc").map(|p| p.to_string()))
        .collect()
}

/// Nodes by name (one pass), for the pattern lookups below.
fn by_name(model: &TypedModel) -> std::collections::HashMap<&str, &TypedNode> {
    model.nodes.iter().map(|n| (n.name.as_str(), n)).collect()
}

/// Swaps each activation-quantisation chain of `pointst3r quantize --to int8` (found by its
/// node names, checked by op) for one [`DynQuant`]. Run on the typed model before tract's
/// declutter, which would rename the chain. Returns how many were fused.
pub fn fuse_dynquant(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    // One patch for every layer, one compaction (a compaction per layer made the int8
    // bundles' load ~2x the fp32 one's).
    let mut patch = TypedModelPatch::default();
    let names = by_name(model);
    let find = |name: &str| names.get(name).copied();
    for p in int8_prefixes(model) {
        let t = |s: &str| format!("{p}.q.{s}");
        let (Some(abs), Some(amax), Some(xq), Some(scale)) = (
            find(&t("abs")).filter(|n| n.op.name() == "Abs"),
            find(&t("amax")),
            find(&t("xq")).filter(|n| n.op.name() == "Cast"),
            find(&t("scale")),
        ) else {
            continue;
        };
        if model.outlet_fact(xq.id.into())?.datum_type != i8::datum_type() {
            continue;
        }
        // Per token when the scale keeps a non-trivial axis (shape [.., T, 1]).
        let per_token = model
            .outlet_fact(amax.id.into())?
            .shape
            .iter()
            .any(|d| !d.is_one());
        let (x, xq_id, scale_id) = (abs.inputs[0], xq.id, scale.id);
        let xw = patch.tap_model(model, x)?;
        let outs = patch.wire_node(t("dynquant"), DynQuant { per_token }, &[xw])?;
        patch.shunt_outside(model, xq_id.into(), outs[0])?;
        patch.shunt_outside(model, scale_id.into(), outs[1])?;
        fused += 1;
    }
    drop(names);
    if fused > 0 {
        patch.apply(model)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(fused)
}

/// The constant of a two-input node's other input, flattened to 1-D, if it is constant.
fn other_const(model: &TypedModel, node: &TypedNode, from: OutletId) -> Option<Arc<Tensor>> {
    if node.inputs.len() != 2 {
        return None;
    }
    let other = if node.inputs[0] == from {
        node.inputs[1]
    } else {
        node.inputs[0]
    };
    let k = model.outlet_fact(other).ok()?.konst.clone()?;
    let len = k.len();
    Some(k.into_tensor().into_shape(&[len]).ok()?.into_arc_tensor())
}

/// The single successor node of `node`'s first output.
fn single_succ<'m>(model: &'m TypedModel, node: &TypedNode) -> Option<&'m TypedNode> {
    match &*node.outputs[0].successors {
        [s] => Some(model.node(s.node)),
        _ => None,
    }
}

/// Swaps each rescale chain (`Cast(f32) -> Mul(weight scales) [-> Slice] -> Mul(scale)
/// [-> Add(bias)]`) for one [`Rescale`]. Run before tract's declutter (which would move the
/// `Slice` of padded outputs into the matmul, undoing the padding) and after
/// `optimize::fold_constants` (operands as plain constants). Returns how many were fused.
pub fn fuse_rescale(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    let mut patch = TypedModelPatch::default();
    let names = by_name(model);
    let find = |name: &str| names.get(name).copied();
    for p in int8_prefixes(model) {
        let t = |s: &str| format!("{p}.q.{s}");
        let Some(accf) = find(&t("accf")).filter(|n| n.op.name() == "Cast") else {
            continue;
        };
        let acc = accf.inputs[0];
        let Some(yw) = single_succ(model, accf).filter(|n| n.name == t("yw")) else {
            continue;
        };
        let Some(ws) = other_const(model, yw, accf.id.into()) else {
            continue;
        };
        let mut last = yw;
        if let Some(sl) = single_succ(model, yw).filter(|n| n.name == t("slice")) {
            last = sl;
        }
        let Some(y) = single_succ(model, last).filter(|n| n.name == t("y")) else {
            continue;
        };
        // The activation scale: the other input of the last Mul, a DynQuant's second output.
        let Some(&scale) = y.inputs.iter().find(|i| i.node != last.id) else {
            continue;
        };
        if scale.slot != 1 || !model.node(scale.node).op_is::<DynQuant>() {
            continue;
        }
        let out_n = model
            .outlet_fact(y.id.into())?
            .shape
            .last()
            .and_then(|d| d.to_usize().ok())
            .context("Rescale: symbolic width")?;
        let mut out_id = y.id;
        let mut bias = None;
        if let Some(add) = single_succ(model, y).filter(|n| n.op.name() == "Add") {
            if let Some(b) = other_const(model, add, y.id.into()).filter(|b| b.len() == out_n) {
                bias = Some(b);
                out_id = add.id;
            }
        }
        if ws.len() < out_n {
            continue;
        }
        let mut inputs = vec![
            patch.tap_model(model, acc)?,
            patch.add_const(t("ws1d"), ws)?,
            patch.tap_model(model, scale)?,
        ];
        let has_bias = bias.is_some();
        if let Some(b) = bias {
            inputs.push(patch.add_const(t("bias1d"), b)?);
        }
        let r = patch.wire_node(t("rescale"), Rescale { out_n, has_bias }, &inputs)?[0];
        patch.shunt_outside(model, out_id.into(), r)?;
        fused += 1;
    }
    drop(names);
    if fused > 0 {
        patch.apply(model)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(fused)
}
