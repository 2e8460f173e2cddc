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

/// `1.5 * 2^23`: adding and subtracting it rounds an f32 of magnitude below 2^22 to the
/// nearest integer, ties to even (IEEE default rounding), in plain arithmetic that
/// vectorises (`f32::round_ties_even` is a libm call on baseline x86-64).
pub(crate) const ROUND_MAGIC: f32 = 12_582_912.0;

/// One row of [`DynQuant`]: quantises `x` into `q` with `scale`.
#[inline(always)]
fn quantize_row(x: &[f32], q: &mut [i8], scale: f32) {
    for (q, &v) in q.iter_mut().zip(x) {
        let r = ((v / scale) + ROUND_MAGIC) - ROUND_MAGIC;
        *q = r.clamp(-127.0, 127.0) as i8;
    }
}

#[inline(always)]
fn abs_max(x: &[f32]) -> f32 {
    x.iter().fold(0f32, |m, &v| {
        let a = v.abs();
        if a > m {
            a
        } else {
            m
        }
    })
}

/// One row of [`Rescale`].
#[inline(always)]
fn rescale_row(acc: &[i32], ws: &[f32], scale: f32, bias: Option<&[f32]>, y: &mut [f32]) {
    match bias {
        Some(b) => {
            for (((y, &a), &w), &b) in y.iter_mut().zip(acc).zip(ws).zip(b) {
                *y = ((a as f32) * w) * scale + b;
            }
        }
        None => {
            for ((y, &a), &w) in y.iter_mut().zip(acc).zip(ws) {
                *y = ((a as f32) * w) * scale;
            }
        }
    }
}

pub(crate) use kernels::quantize_rows;

/// The kernels, compiled once for the baseline and once for AVX2 (the same code, which the
/// compiler vectorises 4 or 8 lanes wide); chosen by CPU features at run time.
mod kernels {
    use super::*;

    pub fn quantize_rows_scalar(
        x: &[f32],
        q: &mut [i8],
        k: usize,
        per_token: bool,
        scales: &mut [f32],
    ) {
        if per_token {
            for ((x, q), s) in x.chunks_exact(k).zip(q.chunks_exact_mut(k)).zip(scales) {
                *s = abs_max(x).max(1e-12) / 127.0;
                quantize_row(x, q, *s);
            }
        } else {
            scales[0] = abs_max(x).max(1e-12) / 127.0;
            quantize_row(x, q, scales[0]);
        }
    }

    pub fn rescale_rows_scalar(
        acc: &[i32],
        np: usize,
        ws: &[f32],
        scales: &[f32],
        bias: Option<&[f32]>,
        y: &mut [f32],
        n: usize,
    ) {
        let per_row = scales.len() > 1;
        for (t, (a, y)) in acc.chunks_exact(np).zip(y.chunks_exact_mut(n)).enumerate() {
            let s = if per_row { scales[t] } else { scales[0] };
            rescale_row(&a[..n], &ws[..n], s, bias, y);
        }
    }

    /// `max |x|` and the quantised row with AVX2 intrinsics (8 lanes), the tail in scalar.
    ///
    /// # Safety
    /// The CPU must support AVX2 (checked by the caller).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn abs_max_avx2(x: &[f32]) -> f32 {
        use std::arch::x86_64::*;
        let n8 = x.len() / 8 * 8;
        let sign = _mm256_set1_ps(-0.0);
        let mut m = _mm256_setzero_ps();
        for i in (0..n8).step_by(8) {
            // SAFETY: i + 8 <= n8 <= x.len().
            let v = unsafe { _mm256_loadu_ps(x.as_ptr().add(i)) };
            m = _mm256_max_ps(m, _mm256_andnot_ps(sign, v));
        }
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` holds 8 f32.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), m) };
        lanes
            .iter()
            .copied()
            .chain([abs_max(&x[n8..])])
            .fold(0f32, |a, b| if b > a { b } else { a })
    }

    /// # Safety
    /// The CPU must support AVX2 (checked by the caller); `q.len() == x.len()`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn quantize_row_avx2(x: &[f32], q: &mut [i8], scale: f32) {
        use std::arch::x86_64::*;
        assert_eq!(x.len(), q.len());
        let n16 = x.len() / 16 * 16;
        let s = _mm256_set1_ps(scale);
        let magic = _mm256_set1_ps(ROUND_MAGIC);
        let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
        let quant = |v: __m256| {
            let r = _mm256_sub_ps(_mm256_add_ps(_mm256_div_ps(v, s), magic), magic);
            // Integral and within [-127, 127] after the clamp: the conversion is exact.
            _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(r, lo), hi))
        };
        for i in (0..n16).step_by(16) {
            // SAFETY: i + 16 <= n16 <= x.len() == q.len().
            unsafe {
                let a = quant(_mm256_loadu_ps(x.as_ptr().add(i)));
                let b = quant(_mm256_loadu_ps(x.as_ptr().add(i + 8)));
                // i32 -> i16 -> i8 with saturation (values already in range); packs works
                // per 128-bit lane, the permute puts the 16 bytes back in order.
                let w = _mm256_packs_epi32(a, b);
                let w = _mm256_permute4x64_epi64(w, 0b11_01_10_00);
                let bytes =
                    _mm_packs_epi16(_mm256_castsi256_si128(w), _mm256_extracti128_si256(w, 1));
                _mm_storeu_si128(q.as_mut_ptr().add(i) as *mut __m128i, bytes);
            }
        }
        quantize_row(&x[n16..], &mut q[n16..], scale);
    }

    /// # Safety
    /// The CPU must support AVX2 (checked by the caller).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub unsafe fn quantize_rows_avx2(
        x: &[f32],
        q: &mut [i8],
        k: usize,
        per_token: bool,
        scales: &mut [f32],
    ) {
        if per_token {
            for ((x, q), s) in x.chunks_exact(k).zip(q.chunks_exact_mut(k)).zip(scales) {
                // SAFETY: AVX2 is present (the caller's contract); the chunks have equal length.
                unsafe {
                    *s = abs_max_avx2(x).max(1e-12) / 127.0;
                    quantize_row_avx2(x, q, *s);
                }
            }
        } else {
            // SAFETY: as above.
            unsafe {
                scales[0] = abs_max_avx2(x).max(1e-12) / 127.0;
                quantize_row_avx2(x, q, scales[0]);
            }
        }
    }

    /// # Safety
    /// The CPU must support AVX2 (checked by the caller).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub unsafe fn rescale_rows_avx2(
        acc: &[i32],
        np: usize,
        ws: &[f32],
        scales: &[f32],
        bias: Option<&[f32]>,
        y: &mut [f32],
        n: usize,
    ) {
        rescale_rows_scalar(acc, np, ws, scales, bias, y, n)
    }

    pub(crate) fn quantize_rows(
        x: &[f32],
        q: &mut [i8],
        k: usize,
        per_token: bool,
        scales: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above).
            return unsafe { quantize_rows_avx2(x, q, k, per_token, scales) };
        }
        quantize_rows_scalar(x, q, k, per_token, scales)
    }

    pub fn rescale_rows(
        acc: &[i32],
        np: usize,
        ws: &[f32],
        scales: &[f32],
        bias: Option<&[f32]>,
        y: &mut [f32],
        n: usize,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above).
            return unsafe { rescale_rows_avx2(acc, np, ws, scales, bias, y, n) };
        }
        rescale_rows_scalar(acc, np, ws, scales, bias, y, n)
    }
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
            kernels::quantize_rows(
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
            kernels::rescale_rows(accs, np, ws, scales, bias, yv.as_slice_mut::<f32>()?, n);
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

#[cfg(test)]
mod tests {
    use super::kernels::*;
    use super::*;

    fn noise(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(747796405).wrapping_add(2891336453);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(747796405).wrapping_add(2891336453);
                ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 6.0
            })
            .collect()
    }

    /// The rounding trick is round-half-to-even on the values quantisation produces.
    #[test]
    fn round_magic_is_half_to_even() {
        for v in [
            0.5f32, 1.5, 2.5, -0.5, -1.5, -2.5, 126.5, -126.5, 3.4999998, 0.49999997, 127.0,
        ] {
            assert_eq!((v + ROUND_MAGIC) - ROUND_MAGIC, v.round_ties_even(), "{v}");
        }
    }

    /// Hand case: one row [-1, 0.5, 0.25]: scale 1/127, q = [-127, 64 (63.5 ties to even: 64), 32 (31.75)].
    #[test]
    fn quantize_hand_case() {
        let mut q = [0i8; 3];
        let mut s = [0f32; 1];
        quantize_rows_scalar(&[-1.0, 0.5, 0.25], &mut q, 3, true, &mut s);
        assert_eq!(s[0], 1.0 / 127.0);
        assert_eq!(q, [-127, 64, 32]);
        // An all-zero row gets the floor scale and zeros, never NaN.
        quantize_rows_scalar(&[0.0; 3], &mut q, 3, true, &mut s);
        assert_eq!(q, [0; 3]);
        assert!(s[0] > 0.0);
    }

    #[test]
    fn dispatched_kernels_match_scalar() {
        for (rows, k) in [(1, 1), (3, 7), (192, 256), (5, 1040)] {
            let x = noise(rows * k, (rows * k) as u32);
            for per_token in [true, false] {
                let ns = if per_token { rows } else { 1 };
                let (mut q1, mut q2) = (vec![0i8; x.len()], vec![0i8; x.len()]);
                let (mut s1, mut s2) = (vec![0f32; ns], vec![0f32; ns]);
                quantize_rows_scalar(&x, &mut q1, k, per_token, &mut s1);
                quantize_rows(&x, &mut q2, k, per_token, &mut s2);
                assert_eq!((q1, s1), (q2, s2));
            }
            // Rescale with padding columns and with/without bias.
            let np = k + 3;
            let acc: Vec<i32> = noise(rows * np, 7)
                .iter()
                .map(|v| (v * 5000.0) as i32)
                .collect();
            let ws = noise(np, 9);
            let b = noise(k, 11);
            for scales in [noise(rows, 13), vec![0.01]] {
                for bias in [None, Some(b.as_slice())] {
                    let (mut y1, mut y2) = (vec![0f32; rows * k], vec![0f32; rows * k]);
                    rescale_rows_scalar(&acc, np, &ws, &scales, bias, &mut y1, k);
                    rescale_rows(&acc, np, &ws, &scales, bias, &mut y2, k);
                    assert_eq!(y1, y2);
                    // Hand-check one element against the formula.
                    let s = if scales.len() > 1 {
                        scales[rows - 1]
                    } else {
                        scales[0]
                    };
                    let i = (rows - 1) * np + k - 1;
                    let want = ((acc[i] as f32) * ws[k - 1]) * s + bias.map_or(0.0, |b| b[k - 1]);
                    assert_eq!(y1[(rows - 1) * k + k - 1], want);
                }
            }
        }
    }
}
