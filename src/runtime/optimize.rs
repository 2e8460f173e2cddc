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

use super::ops::int8linear::Int8Policy;
use tract_onnx::tract_core::ops::konst::Const;
use tract_onnx::tract_core::ops::source::TypedSource;
use tract_onnx::tract_core::prelude::tract_data::TooEarly;

/// Replaces every node whose inputs are all constant with the constant it evaluates to,
/// whatever its size. Every constant-only value is computed (in parallel waves); each value
/// something non-constant reads becomes a constant (a single-output node in place, others
/// through one patch). Returns how many values were swapped in.
pub fn fold_constants(model: &mut TypedModel) -> TractResult<usize> {
    use rayon::prelude::*;
    let mut values: HashMap<OutletId, TValue> = HashMap::new();
    // Candidates: non-source nodes with inputs, in evaluation order. They are evaluated in
    // waves: every candidate whose inputs are all known, in parallel (the weights' chains are
    // independent of each other), until a wave finds none. The same nodes fold as in one
    // sequential pass, since a node is only ever evaluated once its inputs are known.
    let mut pending: Vec<usize> = Vec::new();
    for id in model.eval_order()? {
        let node = &model.nodes[id];
        if node.op_is::<Const>() {
            if let Some(k) = &model.outlet_fact(OutletId::new(id, 0))?.konst {
                values.insert(OutletId::new(id, 0), k.clone().into_tvalue());
            }
        } else if !node.inputs.is_empty() && !node.op_is::<TypedSource>() {
            pending.push(id);
        }
    }
    loop {
        let (ready, rest): (Vec<usize>, Vec<usize>) = pending.iter().partition(|&&id| {
            model.nodes[id]
                .inputs
                .iter()
                .all(|i| values.contains_key(i))
        });
        if ready.is_empty() {
            break;
        }
        pending = rest;
        let evaluated: Vec<(usize, TractResult<Option<TVec<TValue>>>)> = ready
            .par_iter()
            .map(|&id| {
                let node = &model.nodes[id];
                let inputs = node.inputs.iter().map(|i| values[i].clone()).collect();
                (id, node.op.eval_out_of_plan(inputs))
            })
            .collect();
        for (id, r) in evaluated {
            match r {
                Ok(Some(outputs)) => {
                    for (ix, v) in outputs.into_iter().enumerate() {
                        values.insert(OutletId::new(id, ix), v);
                    }
                }
                Ok(None) => {}
                Err(e) if e.root_cause().is::<TooEarly>() => {}
                Err(e) => {
                    return Err(e.context(format!("folding constant node {}", model.nodes[id])))
                }
            }
        }
    }
    let outputs: Vec<OutletId> = model.output_outlets()?.to_vec();
    let mut patch = TypedModelPatch::default();
    let mut swapped = 0;
    let mut keys: Vec<OutletId> = values.keys().copied().collect();
    keys.sort();
    let mut in_place = Vec::new();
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
            let t = values[&outlet].clone().into_tensor().into_arc_tensor();
            if node.outputs.len() == 1 {
                in_place.push((outlet.node, t));
            } else {
                let name = format!("{}.folded.{}", node.name, outlet.slot);
                let wire = patch.add_const(name, t)?;
                patch.shunt_outside(model, outlet, wire)?;
            }
            swapped += 1;
        }
    }
    // A single-output node becomes the constant it evaluates to where it stands (its readers
    // keep their inputs; it drops its own), which costs nothing per reader, unlike a patch
    // that rewires each; what fed only it is dropped by the compaction.
    for (id, t) in in_place {
        let inputs = std::mem::take(&mut model.nodes[id].inputs);
        for (slot, i) in inputs.iter().enumerate() {
            model.nodes[i.node].outputs[i.slot]
                .successors
                .retain(|s| *s != InletId::new(id, slot));
        }
        let fact = TypedFact::try_from(t.clone())?;
        let op = match &fact.exotic_fact {
            Some(exotic) => Const::new_with_exotic_fact(t, exotic.clone())?,
            None => Const::new(t)?,
        };
        let node = &mut model.nodes[id];
        node.outputs[0].fact = fact;
        node.op = Box::new(op);
    }
    if swapped > 0 {
        if !patch.nodes.is_empty() {
            patch.apply(model)?;
        }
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
    optimize_timed(model, int8, &mut LoadPhases::new("graph"))
}

/// Time spent in each load phase of one graph, printed to stderr when the environment sets
/// `POINTST3R_LOAD_PROFILE=1` (`load profile: <graph> <phase> <seconds>`), else nothing.
pub struct LoadPhases {
    label: String,
    at: Option<std::time::Instant>,
}

impl LoadPhases {
    /// Starts timing `label`'s phases if profiling is on.
    pub fn new(label: impl Into<String>) -> Self {
        let on = std::env::var_os("POINTST3R_LOAD_PROFILE").is_some_and(|v| v == "1");
        LoadPhases {
            label: label.into(),
            at: on.then(std::time::Instant::now),
        }
    }

    /// Ends phase `name` (and starts the next).
    pub fn lap(&mut self, name: &str) {
        if let Some(at) = self.at.as_mut() {
            eprintln!(
                "load profile: {} {name} {:.3}",
                self.label,
                at.elapsed().as_secs_f64()
            );
            *at = std::time::Instant::now();
        }
    }
}

/// [`optimize`], timing its phases.
pub fn optimize_timed(
    model: InferenceModel,
    int8: Int8Policy,
    phases: &mut LoadPhases,
) -> TractResult<TypedModel> {
    let mut model = model.into_typed()?;
    phases.lap("into_typed");
    // Weights as plain constants first (f16 casts, int8 dequantisation, broadcast axes), so
    // the int8 patterns below see their constant operands.
    fold_constants(&mut model)?;
    phases.lap("fold");
    if super::ops::qops::fuse_dynquant(&mut model)? > 0 {
        super::ops::qops::fuse_rescale(&mut model)?;
        phases.lap("int8 fusions");
        // Each int8 layer to the kernel measured fastest here (ours, tract's, or f32).
        super::ops::int8linear::swap_int8_layers(&mut model, int8)?;
        phases.lap("int8 kernels (choice, packing)");
    }
    model.declutter()?;
    if fold_constants(&mut model)? > 0 {
        model.declutter()?;
    }
    phases.lap("declutter");
    super::ops::matmul::swap_matmuls(&mut model)?;
    super::ops::attention::fuse_attention(&mut model)?;
    phases.lap("f32 matmul and attention swaps");
    model.optimize()?;
    fold_constants(&mut model)?;
    phases.lap("tract optimize");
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
