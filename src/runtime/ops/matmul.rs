//! The strided f32 matrix product as a tract op, on [`crate::runtime::kernels::sgemm`].
//!
//! [`swap_matmuls`] replaces every f32 `EinSum` that is a (batched) matrix product with rows
//! of the output contiguous — the linear layers against constant weights and the attention
//! products `Q K^T` and `A V` — with [`StridedMatMul`]. Set `POINTST3R_TRACT_MATMUL=1` to keep
//! tract's kernels (comparisons).

use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use crate::runtime::kernels::sgemm::{even_kc, kc_for, sgemm, Isa, Mat, PackedB, MC, MR, NR};

/// How a (batched) product lies in its tensors: `out[b.., i, j] = sum_kk x[b.., i, kk] *
/// w[b.., kk, j]`, every axis given by its stride in each tensor (row-major elements).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Plan {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// `x`'s strides along m and k.
    pub x: (usize, usize),
    /// `w`'s strides along k and n.
    pub w: (usize, usize),
    /// The output's stride along m (along n it is 1).
    pub om: usize,
    /// Batch axes: (size, stride in x, in w, in the output).
    pub batch: Vec<(usize, usize, usize, usize)>,
    pub out_shape: TVec<usize>,
}

impl Plan {
    /// Offsets of every batch entry in x, w and the output.
    pub(crate) fn batch_offsets(&self) -> Vec<(usize, usize, usize)> {
        let mut v = vec![(0, 0, 0)];
        for &(size, sx, sw, so) in &self.batch {
            v = v
                .iter()
                .flat_map(|&(x, w, o)| (0..size).map(move |i| (x + i * sx, w + i * sw, o + i * so)))
                .collect();
        }
        v
    }

    fn flops(&self) -> usize {
        2 * self.m * self.k * self.n * self.batch.iter().map(|b| b.0).product::<usize>()
    }
}

/// A [`Plan`]'s product: `x` the first input; `w` packed at load (`weights`) or the second
/// input, packed per batch entry per call.
#[derive(Debug, Clone)]
pub struct StridedMatMul {
    pub plan: Plan,
    pub weights: Option<Arc<PackedB>>,
    /// A constant `[n]` added to every output row (a following bias `Add`, fused), zero-padded
    /// to whole NR-column panels.
    pub bias: Option<Arc<Vec<f32>>>,
    pub isa: Isa,
}

impl PartialEq for StridedMatMul {
    fn eq(&self, other: &Self) -> bool {
        self.plan == other.plan
            && self.isa == other.isa
            && self.bias == other.bias
            && match (&self.weights, &other.weights) {
                (Some(a), Some(b)) => Arc::ptr_eq(a, b),
                (None, None) => true,
                _ => false,
            }
    }
}
impl Eq for StridedMatMul {}

impl Op for StridedMatMul {
    fn name(&self) -> StaticName {
        "pointst3r.StridedMatMul".into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        let p = &self.plan;
        Ok(vec![format!(
            "m: {} k: {} n: {} batch: {} weights: {}{} ({:?}, MR {MR} NR {NR} KC {} MC {MC})",
            p.m,
            p.k,
            p.n,
            p.batch.iter().map(|b| b.0).product::<usize>(),
            if self.weights.is_some() {
                "packed at load"
            } else {
                "packed per call"
            },
            if self.bias.is_some() {
                ", bias fused"
            } else {
                ""
            },
            self.isa,
            self.weights
                .as_ref()
                .map_or(even_kc(p.k, kc_for(self.isa)), |w| w.kc)
        )])
    }
    op_as_typed_op!();
}

thread_local! {
    /// Per-thread packing buffers: the left operand's block, and the right operand when it
    /// is not a constant. Reused across calls.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

fn plain_f32<'a>(t: &'a TValue, what: &str) -> TractResult<&'a [f32]> {
    t.try_as_plain_ram()
        .with_context(|| format!("StridedMatMul {what}: not in plain memory"))?
        .as_slice::<f32>()
}

impl EvalOp for StridedMatMul {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let p = &self.plan;
        let x = plain_f32(&inputs[0], "input")?;
        // Every element of the output is written by the product (zeroing: one pass over it).
        let mut y = Tensor::zero::<f32>(&p.out_shape)?;
        {
            let mut yv = y.try_as_plain_ram_mut()?;
            let ys = yv.as_slice_mut::<f32>()?;
            SCRATCH.with(|s| -> TractResult<()> {
                let mut s = s.borrow_mut();
                let (apack, bbuf) = &mut *s;
                let mut dynamic = PackedB {
                    k: p.k,
                    n: p.n,
                    kc: even_kc(p.k, kc_for(self.isa)),
                    data: std::mem::take(bbuf),
                };
                let w = match &self.weights {
                    Some(_) => None,
                    None => Some(plain_f32(&inputs[1], "weights")?),
                };
                for (xo, wo, oo) in p.batch_offsets() {
                    let b = match &self.weights {
                        Some(b) => &**b,
                        None => {
                            let w = w.context("StridedMatMul: no weights input")?;
                            ensure!(
                                wo + (p.k - 1) * p.w.0 + (p.n - 1) * p.w.1 < w.len(),
                                "weights too short"
                            );
                            dynamic.pack(
                                w,
                                Mat {
                                    off: wo,
                                    rs: p.w.0,
                                    cs: p.w.1,
                                },
                            );
                            &dynamic
                        }
                    };
                    ensure!(
                        xo + (p.m - 1) * p.x.0 + (p.k - 1) * p.x.1 < x.len(),
                        "input too short"
                    );
                    let am = Mat {
                        off: xo,
                        rs: p.x.0,
                        cs: p.x.1,
                    };
                    sgemm(
                        self.isa,
                        x,
                        am,
                        b,
                        self.bias.as_deref().map(|v| &v[..]),
                        ys,
                        (oo, p.om),
                        p.m,
                        apack,
                    );
                }
                *bbuf = dynamic.data;
                Ok(())
            })?;
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for StridedMatMul {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs.iter().all(|f| f.datum_type == f32::datum_type()),
            "StridedMatMul wants f32"
        );
        Ok(tvec!(f32::fact(&*self.plan.out_shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            (self.plan.flops() / 2).into()
        )))
    }
}

fn row_major_strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// Products smaller than this (FLOPs) stay with tract.
const MIN_FLOPS: usize = 1 << 16;

/// The [`Plan`] of an f32 EinSum that is a (batched) matrix product: leaving out axes of
/// size 1, every axis is a batch axis (in both inputs and the output), an m axis (first input
/// and output), a k axis (both inputs) or an n axis (second input and output); the axes of
/// each of m, k and n merge into one (adjacent in every tensor holding them, in the same
/// order), and n is the output's innermost axis. `None` for anything else.
fn plan(op: &EinSum, xs: &[usize], ws: &[usize], os: &[usize]) -> Option<Plan> {
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() {
        return None;
    }
    let st = [
        row_major_strides(xs),
        row_major_strides(ws),
        row_major_strides(os),
    ];
    // Per kind, the axes as (size, [position, stride] in x, w, out).
    type Ax = (usize, [Option<(usize, usize)>; 3]);
    let (mut batch, mut mm, mut kk, mut nn): (Vec<Ax>, Vec<Ax>, Vec<Ax>, Vec<Ax>) =
        Default::default();
    for axis in op.axes.iter_all_axes() {
        let pos = [&axis.inputs[0], &axis.inputs[1], &axis.outputs[0]];
        if pos.iter().any(|p| p.len() > 1) {
            return None;
        }
        let shapes = [xs, ws, os];
        let mut at = [None; 3];
        let mut dims = [None; 3];
        for t in 0..3 {
            if let Some(&i) = pos[t].first() {
                dims[t] = Some(shapes[t][i]);
                at[t] = Some((i, st[t][i]));
            }
        }
        let size = dims.iter().flatten().copied().max().unwrap_or(1);
        if size == 1 {
            continue;
        }
        // A size-1 entry against a longer one is a broadcast: not a plain product.
        if dims.iter().flatten().any(|&d| d != size) {
            return None;
        }
        let dst = match (at[0].is_some(), at[1].is_some(), at[2].is_some()) {
            (true, true, true) => &mut batch,
            (true, false, true) => &mut mm,
            (true, true, false) => &mut kk,
            (false, true, true) => &mut nn,
            _ => return None,
        };
        dst.push((size, at));
    }
    // Merges a kind's axes (ordered by position in every tensor holding them) into one
    // (size, strides per tensor).
    let merge = |mut axes: Vec<Ax>| -> Option<(usize, [usize; 3])> {
        if axes.is_empty() {
            return None;
        }
        let t0 = (0..3).find(|&t| axes[0].1[t].is_some())?;
        axes.sort_by_key(|a| a.1[t0].map(|p| p.0));
        for w in axes.windows(2) {
            let (outer, inner) = (&w[0], &w[1]);
            for t in 0..3 {
                match (outer.1[t], inner.1[t]) {
                    (Some((po, so)), Some((pi, si))) => {
                        if po >= pi || so != si * inner.0 {
                            return None;
                        }
                    }
                    (None, None) => {}
                    _ => return None,
                }
            }
        }
        let last = axes.last()?;
        let strides = [0, 1, 2].map(|t| last.1[t].map_or(0, |p| p.1));
        Some((axes.iter().map(|a| a.0).product(), strides))
    };
    let (m, ms) = merge(mm)?;
    let (k, ks) = merge(kk)?;
    let (n, ns) = merge(nn)?;
    if ns[2] != 1 {
        return None;
    }
    let plan = Plan {
        m,
        k,
        n,
        x: (ms[0], ks[0]),
        w: (ks[1], ns[1]),
        om: ms[2],
        batch: batch
            .iter()
            .map(|(size, at)| {
                (
                    *size,
                    at[0].map_or(0, |p| p.1),
                    at[1].map_or(0, |p| p.1),
                    at[2].map_or(0, |p| p.1),
                )
            })
            .collect(),
        out_shape: os.into(),
    };
    (plan.flops() >= MIN_FLOPS).then_some(plan)
}

/// The bias of an `Add` that alone reads `node`'s product and adds a constant `[n]` to every
/// row (shaped `[1, .., 1, n]` against the output), and that Add's node id.
fn fusable_bias(
    model: &TypedModel,
    node: &TypedNode,
    plan: &Plan,
) -> TractResult<Option<(Arc<Vec<f32>>, usize)>> {
    use tract_onnx::tract_core::ops::binary::TypedBinOp;
    use tract_onnx::tract_core::ops::math::Add;
    let out = OutletId::new(node.id, 0);
    let [succ] = &*node.outputs[0].successors else {
        return Ok(None);
    };
    if model.output_outlets()?.contains(&out) {
        return Ok(None);
    }
    let add = model.node(succ.node);
    let is_add = add
        .op_as::<TypedBinOp>()
        .is_some_and(|b| b.0.downcast_ref::<Add>().is_some());
    if !is_add || add.inputs.len() != 2 {
        return Ok(None);
    }
    let Some(k) = model.outlet_fact(add.inputs[1 - succ.slot])?.konst.clone() else {
        return Ok(None);
    };
    let os = &plan.out_shape;
    if k.datum_type() != f32::datum_type()
        || k.rank() > os.len()
        || model
            .outlet_fact(OutletId::new(add.id, 0))?
            .shape
            .as_concrete()
            != Some(&os[..])
    {
        return Ok(None);
    }
    // The bias, right-aligned: the output's innermost axes holding n, 1 elsewhere.
    let mut bshape = vec![1; os.len() - k.rank()];
    bshape.extend_from_slice(k.shape());
    let (mut prod, mut inner) = (1, os.len());
    while prod < plan.n && inner > 0 {
        inner -= 1;
        prod *= os[inner];
    }
    let fits = prod == plan.n
        && bshape
            .iter()
            .zip(os.iter())
            .enumerate()
            .all(|(i, (&b, &o))| if i >= inner { b == o } else { b == 1 });
    if !fits {
        return Ok(None);
    }
    let kv = k.try_as_plain_ram().context("bias not in plain memory")?;
    // Padded to whole NR-column panels once here, so no call pads it again.
    let mut bias = kv.as_slice::<f32>()?.to_vec();
    bias.resize(plan.n.div_ceil(NR) * NR, 0.0);
    Ok(Some((Arc::new(bias), add.id)))
}

/// The ISA our f32 matmul (and so fused attention) runs with on this CPU, or why tract's
/// kernels stay: no AVX2 + FMA / AVX-512 here, or `POINTST3R_TRACT_MATMUL` set.
pub fn our_f32_kernel() -> Result<Isa, &'static str> {
    if std::env::var_os("POINTST3R_TRACT_MATMUL").is_some_and(|v| v != "0") {
        return Err("POINTST3R_TRACT_MATMUL is set");
    }
    match Isa::detect() {
        Isa::Scalar => Err("no AVX2 + FMA / AVX-512 here"),
        isa => Ok(isa),
    }
}

/// Swaps every f32 EinSum [`plan`] accepts for a [`StridedMatMul`] (a constant second
/// operand without batch axes packed now), on CPUs with AVX-512 or AVX2 + FMA; elsewhere
/// tract's kernels stay. Run on the decluttered model, before codegen. Patches go in batches so the replaced
/// weights are freed as the packed ones are made (peak memory: the weights plus one batch).
/// Returns how many were swapped.
pub fn swap_matmuls(model: &mut TypedModel) -> TractResult<usize> {
    let Ok(isa) = our_f32_kernel() else {
        return Ok(0);
    };
    const BATCH_BYTES: usize = 256 << 20;
    let mut swapped = 0;
    let mut skip = std::collections::HashSet::new();
    loop {
        let mut patch = TypedModelPatch::default();
        let (mut bytes, mut n) = (0, 0);
        for id in model.eval_order()? {
            let node = &model.nodes[id];
            let Some(op) = node.op_as::<EinSum>() else {
                continue;
            };
            if node.inputs.len() != 2 || skip.contains(&node.name) {
                continue;
            }
            let xf = model.outlet_fact(node.inputs[0])?;
            let wf = model.outlet_fact(node.inputs[1])?;
            let of = model.outlet_fact(OutletId::new(id, 0))?;
            let (Some(xs), Some(ws), Some(os)) = (
                xf.shape.as_concrete(),
                wf.shape.as_concrete(),
                of.shape.as_concrete(),
            ) else {
                continue;
            };
            let types_ok = [xf, wf, of]
                .iter()
                .all(|f| f.datum_type == f32::datum_type());
            let Some(plan) = plan(op, xs, ws, os).filter(|_| types_ok && xf.konst.is_none()) else {
                skip.insert(node.name.clone());
                continue;
            };
            let weights = match &wf.konst {
                Some(w) if plan.batch.is_empty() => {
                    let wv = w
                        .try_as_plain_ram()
                        .context("constant weight not in plain memory")?;
                    let mut b = PackedB::empty(plan.k, plan.n);
                    b.pack(
                        wv.as_slice::<f32>()?,
                        Mat {
                            off: 0,
                            rs: plan.w.0,
                            cs: plan.w.1,
                        },
                    );
                    bytes += b.bytes();
                    Some(Arc::new(b))
                }
                _ => None,
            };
            let mut ins = vec![patch.tap_model(model, node.inputs[0])?];
            if weights.is_none() {
                ins.push(patch.tap_model(model, node.inputs[1])?);
            }
            let (bias, last) =
                fusable_bias(model, node, &plan)?.map_or((None, id), |(b, add)| (Some(b), add));
            let op = StridedMatMul {
                plan,
                weights,
                bias,
                isa,
            };
            let y = patch.wire_node(format!("{}.strided", node.name), op, &ins)?;
            patch.shunt_outside(model, OutletId::new(last, 0), y[0])?;
            n += 1;
            if bytes >= BATCH_BYTES {
                break;
            }
        }
        if n == 0 {
            return Ok(swapped);
        }
        patch.apply(model)?;
        *model = std::mem::take(model).into_compact()?;
        swapped += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::kernels::testing::noise;

    /// The forms tract's declutter leaves ONNX MatMuls in (unit axes dropped or added, the
    /// heads' K split in two): the pass swaps each and the plan computes tract's product.
    #[test]
    fn swapped_plans_match_tract() -> TractResult<()> {
        let (m, k, n) = (37, 300, 45);
        let cases: [(&str, Vec<usize>, Vec<usize>); 5] = [
            ("bmk,kn->bmn", vec![1, m, k], vec![k, n]),
            ("km,kn->mn", vec![k, m], vec![k, n]),
            ("amk,kn->mn", vec![1, m, k], vec![k, n]),
            ("mk,kn->amn", vec![m, k], vec![k, n]),
            ("mbk,bkn->amn", vec![m, 4, k / 4], vec![4, k / 4, n]),
        ];
        let w = noise(k * n, 7);
        check_cases(&cases, &w, true)
    }

    /// The attention products as tract's declutter leaves them (`Q K^T` with the heads as a
    /// batch axis and K transposed; `A V` with V's heads between its k and n axes): both
    /// operands dynamic, packed per call.
    #[test]
    fn attention_products_match_tract() -> TractResult<()> {
        let (h, t, d) = (3, 37, 20);
        let cases: [(&str, Vec<usize>, Vec<usize>); 2] = [
            ("abmk,abnk->bmn", vec![1, h, t, d], vec![1, h, t, d]),
            ("bmk,akcbn->mbn", vec![h, t, t], vec![1, t, 1, h, d]),
        ];
        check_cases(&cases, &[], false)
    }

    /// Builds each `(expr, x shape, w shape)` EinSum (w constant when `const_w`, from `w`),
    /// swaps it, and compares the plan's output with tract's own.
    fn check_cases(
        cases: &[(&str, Vec<usize>, Vec<usize>)],
        w: &[f32],
        const_w: bool,
    ) -> TractResult<()> {
        for (expr, xshape, wshape) in cases {
            let wlen: usize = wshape.iter().product();
            let wdata = if const_w { w.to_vec() } else { noise(wlen, 11) };
            let build = || -> TractResult<TypedModel> {
                let mut model = TypedModel::default();
                let x = model.add_source("x", f32::fact(xshape))?;
                let wk = if const_w {
                    model.add_const("w", tensor1(&wdata).into_shape(wshape)?)?
                } else {
                    model.add_source("w", f32::fact(wshape))?
                };
                let axes: AxesMapping = expr.parse()?;
                let y = model.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[x, wk])?[0];
                model.select_output_outlets(&[y])?;
                Ok(model)
            };
            let mut ours = build()?;
            let swapped = swap_matmuls(&mut ours)?;
            if Isa::detect() != Isa::Scalar {
                assert_eq!(swapped, 1, "{expr}");
            }
            let xlen: usize = xshape.iter().product();
            let x = tensor1(&noise(xlen, 3)).into_shape(xshape)?;
            let mut inputs = tvec!(x.into_tvalue());
            if !const_w {
                inputs.push(tensor1(&wdata).into_shape(wshape)?.into_tvalue());
            }
            let theirs = build()?
                .into_optimized()?
                .into_runnable()?
                .run(inputs.clone())?;
            let got = ours.into_optimized()?.into_runnable()?.run(inputs)?;
            let (a, b) = (
                got[0].to_plain_array_view::<f32>()?,
                theirs[0].to_plain_array_view::<f32>()?,
            );
            assert_eq!(a.shape(), b.shape(), "{expr}");
            for (x, y) in a.iter().zip(b.iter()) {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "{expr}: {x} vs {y}"
                );
            }
        }
        Ok(())
    }

    /// A following `Add` of a `[n]` bias is fused into the product (one node left) and the
    /// plan computes tract's result.
    #[test]
    fn bias_add_is_fused() -> TractResult<()> {
        let (m, k, n) = (37, 300, 45);
        let (w, bias) = (noise(k * n, 7), noise(n, 8));
        let build = || -> TractResult<TypedModel> {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact([1, m, k]))?;
            let wk = model.add_const("w", tensor1(&w).into_shape(&[k, n])?)?;
            let bk = model.add_const("b", tensor1(&bias).into_shape(&[1, 1, n])?)?;
            let axes: AxesMapping = "bmk,kn->bmn".parse()?;
            let y = model.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[x, wk])?[0];
            let z = model.wire_node("add", tract_onnx::tract_core::ops::math::add(), &[y, bk])?[0];
            model.select_output_outlets(&[z])?;
            Ok(model)
        };
        let mut ours = build()?;
        if swap_matmuls(&mut ours)? == 0 {
            return Ok(()); // no AVX-512: nothing to compare
        }
        assert!(ours.nodes.iter().all(|n| n.op.name() != "Add"), "{ours}");
        assert!(ours
            .nodes
            .iter()
            .any(|n| n.op.info().unwrap().concat().contains("bias fused")));
        let x = tensor1(&noise(m * k, 3)).into_shape(&[1, m, k])?;
        let theirs = build()?
            .into_optimized()?
            .into_runnable()?
            .run(tvec!(x.clone().into_tvalue()))?;
        let got = ours
            .into_optimized()?
            .into_runnable()?
            .run(tvec!(x.into_tvalue()))?;
        let (a, b) = (
            got[0].to_plain_array_view::<f32>()?,
            theirs[0].to_plain_array_view::<f32>()?,
        );
        for (x, y) in a.iter().zip(b.iter()) {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{x} vs {y}");
        }
        Ok(())
    }

    /// A product whose output rows are not contiguous, and one too small to be worth it, are
    /// left to tract.
    #[test]
    fn other_einsums_are_left_alone() -> TractResult<()> {
        let cases: [(&str, Vec<usize>, Vec<usize>); 3] = [
            ("mk,kn->nm", vec![60, 40], vec![40, 60]),
            ("mk,kn->mn", vec![4, 6], vec![6, 4]),
            ("bmk,bkn->bmn", vec![3, 40, 50], vec![1, 50, 60]), // broadcast batch axis
        ];
        for (expr, xs, ws) in cases {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact(&xs))?;
            let wlen = ws.iter().product();
            let wk = model.add_const("w", tensor1(&noise(wlen, 1)).into_shape(&ws)?)?;
            let axes: AxesMapping = expr.parse()?;
            let y = model.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[x, wk])?[0];
            model.select_output_outlets(&[y])?;
            assert_eq!(swap_matmuls(&mut model)?, 0, "{expr}");
        }
        Ok(())
    }
}
