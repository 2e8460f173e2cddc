//! How every graph is prepared for tract: our passes around tract's optimiser.
//!
//! tract constant-folds a node only while its output stays within max(its inputs, 4 MiB)
//! (`CONST_FOLD_MEM_BUDGET` in tract-core's `optim`), so in a quantised or fp16 graph the work
//! that turns stored weights into the weights the matmuls use (`Cast` of f16 weights,
//! int8 -> f32 dequantisation, the zero-point column sums over int8 weights) would stay in the
//! plan and run on every call. [`fold_constants`] evaluates every node whose inputs are all
//! constant once, at load, whatever its size: after it no per-run work over weights is left.

use std::collections::HashMap;

use tract_onnx::prelude::*;

use super::int8linear::Int8Policy;
use tract_onnx::tract_core::ops::konst::Const;
use tract_onnx::tract_core::ops::source::TypedSource;
use tract_onnx::tract_core::prelude::tract_data::TooEarly;

/// Replaces every node whose inputs are all constant with the constant it evaluates to,
/// whatever its size. One pass in evaluation order computes every constant-only value; one
/// patch then swaps the values something non-constant reads for constants. Returns how many
/// values were swapped in.
pub fn fold_constants(model: &mut TypedModel) -> TractResult<usize> {
    let mut values: HashMap<OutletId, TValue> = HashMap::new();
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        if node.op_is::<Const>() {
            if let Some(k) = &model.outlet_fact(OutletId::new(id, 0))?.konst {
                values.insert(OutletId::new(id, 0), k.clone().into_tvalue());
            }
            continue;
        }
        if node.inputs.is_empty()
            || node.op_is::<TypedSource>()
            || !node.inputs.iter().all(|i| values.contains_key(i))
        {
            continue;
        }
        let inputs = node.inputs.iter().map(|i| values[i].clone()).collect();
        match node.op.eval_out_of_plan(inputs) {
            Ok(Some(outputs)) => {
                for (ix, v) in outputs.into_iter().enumerate() {
                    values.insert(OutletId::new(id, ix), v);
                }
            }
            Ok(None) => {}
            Err(e) if e.root_cause().is::<TooEarly>() => {}
            Err(e) => return Err(e.context(format!("folding constant node {node}"))),
        }
    }
    let outputs: Vec<OutletId> = model.output_outlets()?.to_vec();
    let mut patch = TypedModelPatch::default();
    let mut swapped = 0;
    let mut keys: Vec<OutletId> = values.keys().copied().collect();
    keys.sort();
    for outlet in keys {
        let node = &model.nodes[outlet.node];
        if node.op_is::<Const>() {
            continue;
        }
        let read_by_non_const = node.outputs[outlet.slot].successors.iter().any(|s| {
            let succ = &model.nodes[s.node];
            !(0..succ.outputs.len()).all(|ix| values.contains_key(&OutletId::new(s.node, ix)))
        });
        if read_by_non_const || outputs.contains(&outlet) {
            let name = format!("{}.folded.{}", node.name, outlet.slot);
            let t = values[&outlet].clone().into_tensor().into_arc_tensor();
            let wire = patch.add_const(name, t)?;
            patch.shunt_outside(model, outlet, wire)?;
            swapped += 1;
        }
    }
    if swapped > 0 {
        patch.apply(model)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(swapped)
}

/// Turns a parsed ONNX graph (input facts set) into the optimised model the runtime plans:
/// [`fold_constants`], the int8 fusions of `qops` and the int8 kernel choice
/// (`int8linear`), tract's declutter, another fold, our f32
/// matmuls against constant weights (`sgemm`, AVX-512 CPUs), tract's codegen, and a last fold
/// for anything the codegen derived from weights.
pub fn optimize(model: InferenceModel, int8: Int8Policy) -> TractResult<TypedModel> {
    let mut model = model.into_typed()?;
    // Weights as plain constants first (f16 casts, int8 dequantisation, broadcast axes), so
    // the int8 patterns below see their constant operands.
    fold_constants(&mut model)?;
    if super::qops::fuse_dynquant(&mut model)? > 0 {
        super::qops::fuse_rescale(&mut model)?;
        // Each int8 layer to the kernel measured fastest here (ours, tract's, or f32).
        super::int8linear::swap_int8_layers(&mut model, int8)?;
    }
    model.declutter()?;
    if fold_constants(&mut model)? > 0 {
        model.declutter()?;
    }
    super::sgemm::swap_matmuls(&mut model)?;
    super::attention::fuse_attention(&mut model)?;
    model.optimize()?;
    fold_constants(&mut model)?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::cast::cast;
    use tract_onnx::tract_core::ops::math;

    /// An f16 weight cast to f32 (5 MiB out, over tract's own 4 MiB fold budget) then used by
    /// an add: after the fold the graph holds one constant and the add, and computes the same.
    #[test]
    fn folds_large_weight_casts_and_keeps_results() -> TractResult<()> {
        let n = 1280 * 1024;
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([n]))?;
        let w: Vec<half::f16> = (0..n)
            .map(|i| half::f16::from_f32((i % 7) as f32))
            .collect();
        let w = m.add_const("w", tensor1(&w))?;
        let wf = m.wire_node("cast", cast(f32::datum_type()), &[w])?[0];
        let y = m.wire_node("add", math::add(), &[x, wf])?[0];
        m.select_output_outlets(&[y])?;
        let folded = fold_constants(&mut m)?;
        assert_eq!(folded, 1);
        assert!(m.nodes.iter().all(|n| n.op.name() != "Cast"), "{m}");
        let x: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let out = m.into_runnable()?.run(tvec!(tensor1(&x).into_tvalue()))?;
        let out = out[0].to_plain_array_view::<f32>()?;
        for (i, v) in out.iter().enumerate().step_by(9973) {
            assert_eq!(*v, i as f32 + (i % 7) as f32);
        }
        Ok(())
    }
}
