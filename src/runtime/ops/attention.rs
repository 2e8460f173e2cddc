//! Attention as one op: `softmax(scale * Q K^T) V`, a block of query rows at a time.
//!
//! Unfused, every attention head materialises its `[tokens, tokens]` score matrix three times
//! over: the product `Q K^T` writes it, the scale multiply and the softmax read and write it,
//! and `A V` reads it back. At 768 tokens that is 2.4 MB per head, past the L2 cache, so the
//! attention products ran memory-bound (~50 GFLOP/s per core against 100-130 for the linear
//! layers). [`FusedAttention`] packs a head's `K^T` and `V` once, then for each block of
//! [`ROWS`] query rows computes the scores, scales them, softmaxes each row and multiplies by
//! `V` while the block (`ROWS x tokens`, 344 KB at 768 tokens) stays in L2.
//!
//! The softmax is ours ([`softmax_rows`](crate::runtime::kernels::softmax::softmax_rows)): one pass for the row's maximum of the scaled
//! scores, one that writes `exp(scale * x - max)` in place and sums it (AVX-512, 16 lanes;
//! tract's x86 softmax kernels are 8-lane AVX2 and take four passes with the scale), and the
//! division by the sum is applied to the `A V` output row (64 values) instead of the scores
//! row (768). `exp` is Cody-Waite reduction and a degree-5 polynomial (the coefficients
//! tract uses), so results agree with the unfused graph to float rounding (tested), not
//! bit for bit.
//!
//! [`fuse_attention`] finds the chain `StridedMatMul (Q K^T) -> [Mul by a scalar constant] ->
//! Softmax (last axis) -> StridedMatMul (A V)` that [`swap_matmuls`](super::matmul::swap_matmuls)
//! leaves and swaps it for one node. `POINTST3R_UNFUSED_ATTENTION=1` keeps the chain
//! (comparisons).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::Mul;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::matmul::{Plan, StridedMatMul};
use crate::runtime::kernels::sgemm::{sgemm, Isa, Mat, PackedB};
use crate::runtime::kernels::softmax::softmax_rows;

/// Query rows per block.
pub const ROWS: usize = 112;

/// `out = softmax(scale * q . k) . v` per batch entry, with `qk` the plan of the first
/// product (`x` = input 0, `w` = input 1) and `av` of the second (`x` = the softmax,
/// `w` = input 2).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FusedAttention {
    pub qk: Plan,
    pub av: Plan,
    /// The scale's f32 bits (`None`: no scale multiply).
    pub scale: Option<u32>,
    pub isa: Isa,
}

impl Op for FusedAttention {
    fn name(&self) -> StaticName {
        "pointst3r.FusedAttention".into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        let (qk, av) = (&self.qk, &self.av);
        Ok(vec![format!(
            "queries: {} keys: {} depth: {} value depth: {} batch: {} scale: {:?} ({:?}, {ROWS} rows per block)",
            qk.m,
            qk.n,
            qk.k,
            av.n,
            qk.batch.iter().map(|b| b.0).product::<usize>(),
            self.scale.map(f32::from_bits),
            self.isa
        )])
    }
    op_as_typed_op!();
}

thread_local! {
    /// Per-thread buffers: the left operand's packing, `K^T` and `V` packed, the score block.
    static SCRATCH: std::cell::RefCell<[Vec<f32>; 4]> =
        const { std::cell::RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new()]) };
}

fn plain_f32<'a>(t: &'a TValue, what: &str) -> TractResult<&'a [f32]> {
    t.try_as_plain_ram()
        .with_context(|| format!("FusedAttention {what}: not in plain memory"))?
        .as_slice::<f32>()
}

/// Whether a matrix at `(off, rs, cs)` with `rows x cols` elements lies within `len`.
fn fits(off: usize, (rs, cs): (usize, usize), rows: usize, cols: usize, len: usize) -> bool {
    off + (rows - 1) * rs + (cols - 1) * cs < len
}

impl EvalOp for FusedAttention {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (qk, av) = (&self.qk, &self.av);
        let q = plain_f32(&inputs[0], "queries")?;
        let k = plain_f32(&inputs[1], "keys")?;
        let v = plain_f32(&inputs[2], "values")?;
        let scale = self.scale.map_or(1.0, f32::from_bits);
        let n = qk.n;
        let mut y = Tensor::zero::<f32>(&av.out_shape)?;
        {
            let mut yv = y.try_as_plain_ram_mut()?;
            let ys = yv.as_slice_mut::<f32>()?;
            SCRATCH.with(|s| -> TractResult<()> {
                let mut s = s.borrow_mut();
                let [apack, kbuf, vbuf, scores] = &mut *s;
                let mut kt = PackedB::empty(qk.k, qk.n);
                kt.data = std::mem::take(kbuf);
                let mut vp = PackedB::empty(av.k, av.n);
                vp.data = std::mem::take(vbuf);
                scores.resize(ROWS * n, 0.0);
                let mut inv = [0f32; ROWS];
                let entries = qk.batch_offsets().into_iter().zip(av.batch_offsets());
                for ((qx, kw, _), (_, vw, out)) in entries {
                    ensure!(fits(qx, qk.x, qk.m, qk.k, q.len()), "queries too short");
                    ensure!(fits(kw, qk.w, qk.k, qk.n, k.len()), "keys too short");
                    ensure!(fits(vw, av.w, av.k, av.n, v.len()), "values too short");
                    kt.pack(
                        k,
                        Mat {
                            off: kw,
                            rs: qk.w.0,
                            cs: qk.w.1,
                        },
                    );
                    vp.pack(
                        v,
                        Mat {
                            off: vw,
                            rs: av.w.0,
                            cs: av.w.1,
                        },
                    );
                    for r0 in (0..qk.m).step_by(ROWS) {
                        let rows = ROWS.min(qk.m - r0);
                        let block = &mut scores[..rows * n];
                        let qm = Mat {
                            off: qx + r0 * qk.x.0,
                            rs: qk.x.0,
                            cs: qk.x.1,
                        };
                        sgemm(self.isa, q, qm, &kt, None, block, (0, n), rows, apack);
                        softmax_rows(self.isa, block, n, scale, &mut inv[..rows]);
                        let pm = Mat {
                            off: 0,
                            rs: n,
                            cs: 1,
                        };
                        let at = (out + r0 * av.om, av.om);
                        sgemm(self.isa, block, pm, &vp, None, ys, at, rows, apack);
                        for (r, &f) in inv[..rows].iter().enumerate() {
                            let o = at.0 + r * av.om;
                            ys[o..o + av.n].iter_mut().for_each(|y| *y *= f);
                        }
                    }
                }
                *kbuf = kt.data;
                *vbuf = vp.data;
                Ok(())
            })?;
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for FusedAttention {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs.len() == 3 && inputs.iter().all(|f| f.datum_type == f32::datum_type()),
            "FusedAttention wants three f32 inputs"
        );
        Ok(tvec!(f32::fact(&*self.av.out_shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let batch: usize = self.qk.batch.iter().map(|b| b.0).product();
        let fma = batch * self.qk.m * self.qk.n * (self.qk.k + self.av.n);
        Ok(tvec!(
            (Cost::FMA(f32::datum_type()), fma.into()),
            (Cost::Div(f32::datum_type()), (batch * self.qk.m).into())
        ))
    }
}

/// The node that alone reads `outlet` (and the input slot it reads it on), if `outlet` is not
/// a model output.
fn sole_reader(model: &TypedModel, outlet: OutletId) -> TractResult<Option<(usize, usize)>> {
    if model.output_outlets()?.contains(&outlet) {
        return Ok(None);
    }
    Ok(
        match &*model.nodes[outlet.node].outputs[outlet.slot].successors {
            [s] => Some((s.node, s.slot)),
            _ => None,
        },
    )
}

/// A per-call (no constant weights, no bias) product's plan.
fn dynamic_product(node: &TypedNode) -> Option<&StridedMatMul> {
    node.op_as::<StridedMatMul>()
        .filter(|op| op.weights.is_none() && op.bias.is_none() && node.inputs.len() == 2)
}

/// The attention chain starting at `node` (the `Q K^T` product): the fused op, its three
/// inputs and the node whose output it replaces.
fn chain(
    model: &TypedModel,
    node: &TypedNode,
) -> TractResult<Option<(FusedAttention, [OutletId; 3], usize)>> {
    let Some(qk) = dynamic_product(node) else {
        return Ok(None);
    };
    let Some((mut next, _)) = sole_reader(model, OutletId::new(node.id, 0))? else {
        return Ok(None);
    };
    let shape = &qk.plan.out_shape;
    let mut scale = None;
    if let Some(bin) = model.nodes[next].op_as::<TypedBinOp>() {
        let mul = &model.nodes[next];
        if bin.0.downcast_ref::<Mul>().is_none() || mul.inputs.len() != 2 {
            return Ok(None);
        }
        let other = if mul.inputs[0].node == node.id {
            mul.inputs[1]
        } else {
            mul.inputs[0]
        };
        let fact = model.outlet_fact(other)?;
        let Some(k) = fact.konst.as_ref() else {
            return Ok(None);
        };
        let out = model.outlet_fact(OutletId::new(mul.id, 0))?;
        if k.datum_type() != f32::datum_type()
            || k.len() != 1
            || out.shape.as_concrete() != Some(&shape[..])
            || out.datum_type != f32::datum_type()
        {
            return Ok(None);
        }
        let kv = k.try_as_plain_ram().context("scale not in plain memory")?;
        scale = Some(kv.as_slice::<f32>()?[0].to_bits());
        let Some((after, _)) = sole_reader(model, OutletId::new(mul.id, 0))? else {
            return Ok(None);
        };
        next = after;
    }
    let sm = &model.nodes[next];
    let Some(softmax) = sm.op_as::<Softmax>() else {
        return Ok(None);
    };
    let last = shape.len().saturating_sub(1);
    if softmax.kind != SoftmaxKind::Softmax
        || softmax.quant_output_dt.is_some()
        || softmax.axes[..] != [last]
        || shape.last() != Some(&qk.plan.n)
    {
        return Ok(None);
    }
    let Some((avn, slot)) = sole_reader(model, OutletId::new(sm.id, 0))? else {
        return Ok(None);
    };
    let av_node = &model.nodes[avn];
    let Some(av) = dynamic_product(av_node) else {
        return Ok(None);
    };
    let (p, a) = (&qk.plan, &av.plan);
    // The second product reads the softmax as its left operand, laid out as the first
    // product wrote it: same rows, same batch entries.
    let same_layout = slot == 0
        && a.m == p.m
        && a.k == p.n
        && p.om == p.n
        && a.x == (p.om, 1)
        && p.batch_offsets()
            .iter()
            .map(|e| e.2)
            .eq(a.batch_offsets().iter().map(|e| e.0));
    if !same_layout || qk.isa != av.isa {
        return Ok(None);
    }
    let op = FusedAttention {
        qk: p.clone(),
        av: a.clone(),
        scale,
        isa: qk.isa,
    };
    Ok(Some((
        op,
        [node.inputs[0], node.inputs[1], av_node.inputs[1]],
        avn,
    )))
}

/// Swaps every attention chain (see the module doc) for a [`FusedAttention`]. Run after
/// [`swap_matmuls`](super::matmul::swap_matmuls), before codegen. Returns how many were fused.
pub fn fuse_attention(model: &mut TypedModel) -> TractResult<usize> {
    if std::env::var_os("POINTST3R_UNFUSED_ATTENTION").is_some_and(|v| v != "0") {
        return Ok(0);
    }
    let mut patch = TypedModelPatch::default();
    let mut n = 0;
    for id in model.eval_order()? {
        let Some((op, ins, last)) = chain(model, &model.nodes[id])? else {
            continue;
        };
        let name = format!("{}.fused_attention", model.nodes[id].name);
        let taps = ins
            .iter()
            .map(|&i| patch.tap_model(model, i))
            .collect::<TractResult<TVec<_>>>()?;
        let y = patch.wire_node(name, op, &taps)?;
        patch.shunt_outside(model, OutletId::new(last, 0), y[0])?;
        n += 1;
    }
    if n > 0 {
        patch.apply(model)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::kernels::testing::noise64 as noise;
    use crate::runtime::ops::matmul::swap_matmuls;
    use tract_onnx::tract_core::axes::AxesMapping;
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math;

    /// How the attention of one block looks to tract after declutter: `q [h, m, d]`,
    /// `k [h, t, d]`, `v [h, t, e]`; scores `hmd,htd->hmt`, an optional scale multiply,
    /// softmax on `softmax_axis`, then `values` (e.g. `hmt,hte->mhe`: heads interleaved in
    /// the output as the network's reshape wants them).
    struct Case {
        h: usize,
        m: usize,
        t: usize,
        d: usize,
        e: usize,
        scale: Option<f32>,
        softmax_axis: usize,
        values: &'static str,
        /// A second reader of the scores (the fusion must then leave the chain alone).
        tap_scores: bool,
    }

    fn model(c: &Case) -> TractResult<TypedModel> {
        let mut m = TypedModel::default();
        let q = m.add_source("q", f32::fact([c.h, c.m, c.d]))?;
        let k = m.add_source("k", f32::fact([c.h, c.t, c.d]))?;
        let v = m.add_source("v", f32::fact([c.h, c.t, c.e]))?;
        let qk: AxesMapping = "hmd,htd->hmt".parse()?;
        let mut s = m.wire_node("qk", EinSum::new(qk, f32::datum_type()), &[q, k])?[0];
        let scores = s;
        if let Some(scale) = c.scale {
            let k = m.add_const("scale_value", tensor3(&[[[scale]]]))?;
            s = m.wire_node("scale", math::mul(), &[s, k])?[0];
        }
        let sm = Softmax::new(tvec![c.softmax_axis], None, SoftmaxKind::Softmax);
        let p = m.wire_node("softmax", sm, &[s])?[0];
        let av: AxesMapping = c.values.parse()?;
        let y = m.wire_node("av", EinSum::new(av, f32::datum_type()), &[p, v])?[0];
        let mut outs = vec![y];
        if c.tap_scores {
            outs.push(m.wire_node("tap", math::add(), &[scores, scores])?[0]);
        }
        m.select_output_outlets(&outs)?;
        Ok(m)
    }

    fn inputs(c: &Case) -> TVec<TValue> {
        let mk = |shape: [usize; 3], seed| {
            tensor1(&noise(shape.iter().product(), seed))
                .into_shape(&shape)
                .unwrap()
                .into_tvalue()
        };
        tvec![
            mk([c.h, c.m, c.d], 1),
            mk([c.h, c.t, c.d], 2),
            mk([c.h, c.t, c.e], 3)
        ]
    }

    /// Runs the case three ways: tract alone, our products unfused, our products fused.
    /// Returns the outputs and how many chains were fused.
    fn run3(c: &Case) -> TractResult<([Vec<f32>; 3], usize)> {
        let run = |mut m: TypedModel, fuse: bool| -> TractResult<(Vec<f32>, usize)> {
            let mut fused = 0;
            if fuse {
                swap_matmuls(&mut m)?;
                fused = fuse_attention(&mut m)?;
            }
            let out = m.into_optimized()?.into_runnable()?.run(inputs(c))?;
            Ok((
                out[0]
                    .to_plain_array_view::<f32>()?
                    .iter()
                    .copied()
                    .collect(),
                fused,
            ))
        };
        let tract = run(model(c)?, false)?.0;
        let mut unfused = model(c)?;
        swap_matmuls(&mut unfused)?;
        let unfused = run(unfused, false)?.0;
        let (fused, n) = run(model(c)?, true)?;
        Ok(([tract, unfused, fused], n))
    }

    fn base() -> Case {
        Case {
            h: 3,
            m: 250,
            t: 130,
            d: 40,
            e: 24,
            scale: Some(0.125),
            softmax_axis: 2,
            values: "hmt,hte->hme",
            tap_scores: false,
        }
    }

    #[test]
    fn fused_matches_unfused_and_tract() -> TractResult<()> {
        if Isa::detect() == Isa::Scalar {
            eprintln!(
                "no AVX2 / AVX-512 here: swap_matmuls keeps tract's kernels, nothing to fuse"
            );
            return Ok(());
        }
        // Rows past one block and a partial last block (250 = 2 x 112 + 26), key counts not a
        // multiple of the 32-column panels, with and without the scale, heads laid out
        // outermost or interleaved in the output.
        let cases = [
            base(),
            Case {
                scale: None,
                ..base()
            },
            Case {
                values: "hmt,hte->mhe",
                ..base()
            },
            Case {
                h: 2,
                m: 112,
                t: 96,
                d: 64,
                e: 64,
                values: "hmt,hte->mhe",
                ..base()
            },
        ];
        for (i, c) in cases.iter().enumerate() {
            let ([tract, unfused, fused], n) = run3(c)?;
            assert_eq!(n, 1, "case {i}: the chain was not fused");
            assert_eq!(unfused.len(), fused.len());
            let worst = |a: &[f32]| {
                a.iter()
                    .zip(&fused)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max)
            };
            // Outputs are averages of values in [-2, 2]: float rounding is ~1e-7.
            let (u, t) = (worst(&unfused), worst(&tract));
            assert!(u < 2e-6, "case {i}: {u} from our unfused products");
            assert!(t < 2e-6, "case {i}: {t} from tract");
        }
        Ok(())
    }

    #[test]
    fn other_chains_are_left_alone() -> TractResult<()> {
        if Isa::detect() == Isa::Scalar {
            return Ok(());
        }
        let cases = [
            // Softmax over the queries, not the keys.
            Case {
                softmax_axis: 1,
                values: "hmt,hme->hte",
                m: 130,
                t: 130,
                ..base()
            },
            // The scores read by something else too.
            Case {
                tap_scores: true,
                ..base()
            },
        ];
        for (i, c) in cases.iter().enumerate() {
            let ([tract, _, fused], n) = run3(c)?;
            assert_eq!(n, 0, "case {i} was fused");
            let worst = tract
                .iter()
                .zip(&fused)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-5, "case {i}: {worst} from tract");
        }
        Ok(())
    }
}
