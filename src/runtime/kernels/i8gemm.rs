//! int8 matrix products of our own, for x86 CPUs with and without VNNI.
//!
//! On such CPUs tract 0.23 runs `MatMulInteger` through `avx2_mmm_i32_8x8` (i8 widened to
//! i32): the int8 bundle tracked 2.5-3x slower than fp32. AVX2 and AVX-512BW have
//! `vpmaddubsw` (u8 x s8 byte pairs summed into s16) and `vpmaddwd` (s16 pairs into s32):
//! three instructions per 4 x 16 (or 4 x 8) multiply-adds, against one FMA per 16 (or 8) in
//! f32. This module is that product with the activation side made unsigned:
//!
//! - activations: the per-token symmetric int8 values `q` of the graph (`qops::DynQuant`'s
//!   arithmetic, bit for bit), stored as `u = q + 128` (u8);
//! - weights: the bundle's per-channel int8 weights `w8`, requantised at load to 7 bits,
//!   `w7 = round_half_even(w8 / 2)` in [-64, 64] with the channel scale doubled (exact), so a
//!   `vpmaddubsw` pair `u0 w0 + u1 w1` is at most 255 * 128 = 32640 in magnitude and never
//!   saturates its s16 lane (the test `worst_case_does_not_saturate` runs the extremes);
//! - `sum_k q w7 = sum_k u w7 - 128 sum_k w7`: the column sums are taken at load;
//! - the rescale `((acc as f32) * wscale[n]) * scale[row] + bias[n]` is fused into the
//!   tile's store.
//!
//! The 7-bit weights are the accuracy cost of this path (onnxruntime's `reduce_range` makes
//! the same trade on these CPUs); `tests/quantized.rs` holds it to the same fidelity bounds as
//! every other int8 path.
//!
//! With VNNI (AVX-512 VNNI, or AVX-VNNI on 256-bit vectors) one `vpdpbusd` sums four u8 x s8
//! products straight into an i32 lane: no s16 intermediate to saturate, so those packings keep
//! the bundle's full 8-bit weights (`w = w8`, scale as stored, `corr = 128 sum_k w8`) and one
//! instruction replaces three. Whether one of our kernels, tract's int8 or f32 on dequantised
//! weights runs a layer is measured at load (`qops::choose_int8_kernels`).

/// Which micro-kernel runs: the packing (NR columns per panel) follows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum I8Isa {
    /// The reference: any packing, plain Rust.
    Scalar,
    /// 256-bit `vpmaddubsw`: 4 x 16 tiles.
    Avx2,
    /// 512-bit `vpmaddubsw`: 12 x 32 tiles.
    Avx512bw,
    /// 256-bit `vpdpbusd` (AVX-VNNI), full 8-bit weights: 4 x 16 tiles.
    AvxVnni,
    /// 512-bit `vpdpbusd` (AVX-512 VNNI), full 8-bit weights: 12 x 32 tiles.
    Avx512Vnni,
}

impl I8Isa {
    /// The fastest kernel this CPU runs.
    pub fn detect() -> I8Isa {
        #[cfg(target_arch = "x86_64")]
        {
            for isa in [I8Isa::Avx512Vnni, I8Isa::AvxVnni] {
                if isa.available() {
                    return isa;
                }
            }
            if std::arch::is_x86_feature_detected!("avx512bw") {
                return I8Isa::Avx512bw;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return I8Isa::Avx2;
            }
        }
        I8Isa::Scalar
    }

    /// Whether this CPU can run `self`.
    pub fn available(self) -> bool {
        match self {
            I8Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            I8Isa::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            I8Isa::Avx512bw => std::arch::is_x86_feature_detected!("avx512bw"),
            #[cfg(target_arch = "x86_64")]
            I8Isa::AvxVnni => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("avxvnni")
            }
            #[cfg(target_arch = "x86_64")]
            I8Isa::Avx512Vnni => {
                std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Rows of a micro-tile.
    pub fn mr(self) -> usize {
        match self {
            I8Isa::Avx2 | I8Isa::AvxVnni => 4,
            I8Isa::Scalar | I8Isa::Avx512bw | I8Isa::Avx512Vnni => 12,
        }
    }

    /// Columns of a weight panel.
    pub fn nr(self) -> usize {
        match self {
            I8Isa::Avx2 | I8Isa::AvxVnni => 16,
            I8Isa::Scalar | I8Isa::Avx512bw | I8Isa::Avx512Vnni => 32,
        }
    }

    /// Whether the packing keeps the full 8-bit weights (the VNNI kernels, which cannot
    /// saturate) rather than the 7-bit halves `vpmaddubsw` needs.
    pub fn full_weights(self) -> bool {
        matches!(self, I8Isa::AvxVnni | I8Isa::Avx512Vnni)
    }

    pub fn name(self) -> &'static str {
        match self {
            I8Isa::Scalar => "scalar",
            I8Isa::Avx2 => "avx2",
            I8Isa::Avx512bw => "avx512bw",
            I8Isa::AvxVnni => "avxvnni",
            I8Isa::Avx512Vnni => "avx512vnni",
        }
    }
}

/// `w8 / 2` rounded half to even: the 7-bit weight (in [-64, 64] for `w8` in [-128, 127]).
/// In integers: `w8 = 2h + r` (`h = w8 >> 1`, floor); an odd `w8` is a tie, rounded up when
/// `h` is odd.
#[inline]
pub fn halve(w8: i8) -> i8 {
    let h = w8 >> 1;
    h + (w8 & h & 1)
}

/// A constant int8 weight `[k, n]` (row-major, per output channel scales) packed for one
/// [`I8Isa`], with the rescale's per-column factors and the optional bias.
#[derive(Debug, Clone)]
pub struct PackedI8 {
    pub k: usize,
    pub n: usize,
    /// Packed for this kernel's panel width.
    pub isa: I8Isa,
    /// `ceil(k / 4)`: activation rows are stored with `4 * kq` bytes.
    pub kq: usize,
    /// Per NR-column panel, per k-quad, NR columns x 4 bytes (k, k+1, k+2, k+3), zero padded.
    data: Vec<i8>,
    /// `128 * sum_k w[k, j]` (`w` = w7, or w8 for [`I8Isa::full_weights`]), padded to
    /// whole panels.
    corr: Vec<i32>,
    /// `2 * wscale[j]` (w7) or `wscale[j]` (w8), padded.
    scale: Vec<f32>,
    /// The bias, padded (zeros when there is none).
    bias: Option<Vec<f32>>,
}

impl PackedI8 {
    /// Packs `w8 [k, ldw]` (row-major; only the first `n` columns are used) with its
    /// per-column scales `ws` (at least `n`) and the optional bias (`n` values).
    pub fn new(
        isa: I8Isa,
        w8: &[i8],
        (k, ldw, n): (usize, usize, usize),
        ws: &[f32],
        bias: Option<&[f32]>,
    ) -> PackedI8 {
        assert!(n <= ldw && w8.len() == k * ldw, "PackedI8: weights shape");
        assert!(ws.len() >= n, "PackedI8: scales shorter than n");
        assert!(
            bias.is_none_or(|b| b.len() >= n),
            "PackedI8: bias shorter than n"
        );
        let nr = isa.nr();
        let full = isa.full_weights();
        let kq = k.div_ceil(4);
        let panels = n.div_ceil(nr);
        let plen = kq * nr * 4;
        let mut data = vec![0i8; panels * plen];
        let mut corr = vec![0i32; panels * nr];
        // One panel (nr columns) at a time, written in order and read a few rows at a time;
        // panels are independent, so they are packed in parallel. Padding (k past the last
        // row, columns past n) stays 0.
        use rayon::prelude::*;
        data.par_chunks_mut(plen.max(1))
            .zip(corr.par_chunks_mut(nr))
            .enumerate()
            .for_each(|(p, (panel, corr))| {
                let cols = nr.min(n - p * nr);
                for (q, quad) in panel.chunks_exact_mut(nr * 4).enumerate() {
                    for b in 0..4.min(k - q * 4) {
                        let at = (q * 4 + b) * ldw + p * nr;
                        for (c, &v) in w8[at..at + cols].iter().enumerate() {
                            let w = if full { v } else { halve(v) };
                            quad[c * 4 + b] = w;
                            corr[c] += 128 * i32::from(w);
                        }
                    }
                }
            });
        let pad = |v: &[f32]| -> Vec<f32> {
            let mut p = v[..n].to_vec();
            p.resize(panels * nr, 0.0);
            p
        };
        let f = if full { 1.0 } else { 2.0 };
        let scale: Vec<f32> = pad(ws).iter().map(|s| f * s).collect();
        PackedI8 {
            k,
            n,
            isa,
            kq,
            data,
            corr,
            scale,
            bias: bias.map(pad),
        }
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(self.isa.nr())
    }

    fn panel(&self, p: usize) -> &[i8] {
        let len = self.kq * self.isa.nr() * 4;
        &self.data[p * len..(p + 1) * len]
    }

    pub fn has_bias(&self) -> bool {
        self.bias.is_some()
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.data.len()
            + self.corr.len() * 4
            + self.scale.len() * 4 * (1 + self.bias.is_some() as usize)
    }
}

/// Quantised activations `q [m, k]` as the kernels read them: `u = q + 128` (u8), per block
/// of MR rows, per k-quad, MR rows x 4 bytes (one broadcast each); the k padding holds 128
/// (q = 0), rows past `m` repeat the last row (computed, never stored).
pub fn pack_rows(isa: I8Isa, q: &[i8], m: usize, k: usize, out: &mut Vec<u8>) {
    assert_eq!(
        q.len(),
        m * k,
        "pack_rows: {} values for {m} x {k}",
        q.len()
    );
    let (mr, kq) = (isa.mr(), k.div_ceil(4));
    let blocks = m.div_ceil(mr);
    out.clear();
    out.resize(blocks * kq * mr * 4, 0);
    if k == 0 {
        return;
    }
    let k4 = k / 4;
    for (b, block) in out.chunks_exact_mut(kq * mr * 4).enumerate() {
        for r in 0..mr {
            let row = (b * mr + r).min(m - 1);
            let src = &q[row * k..(row + 1) * k];
            // Whole quads as u32: flipping each byte's sign bit is `q + 128` as u8.
            for (qi, quad) in src.chunks_exact(4).enumerate() {
                let v = u32::from_ne_bytes([
                    quad[0] as u8,
                    quad[1] as u8,
                    quad[2] as u8,
                    quad[3] as u8,
                ]) ^ 0x8080_8080;
                let at = (qi * mr + r) * 4;
                block[at..at + 4].copy_from_slice(&v.to_ne_bytes());
            }
            if k4 < kq {
                // The last, partial quad: padding bytes hold 128 (q = 0).
                let at = (k4 * mr + r) * 4;
                for j in 0..4 {
                    let kk = k4 * 4 + j;
                    block[at + j] = if kk < k { (src[kk] as u8) ^ 0x80 } else { 128 };
                }
            }
        }
    }
}

/// Where a tile's results go: rows `r0..r0 + rows` of the output, columns of panel `p`;
/// `ap` is the row block's packing (`kq * MR * 4` bytes).
#[derive(Debug, Clone, Copy)]
struct Tile<'a> {
    ap: &'a [u8],
    r0: usize,
    rows: usize,
    p: usize,
}

/// `y [m, n] = ((sum_k q w7 as f32) * 2 wscale[n]) * scales[row or 0] (+ bias[n])` for the
/// quantised activations `q [m, k]` and `scales` one per row or one in all. Runs the
/// packing's kernel where the CPU has it, the scalar one otherwise. `scratch` holds the
/// packed rows (reused across calls).
pub fn gemm_i8(
    q: &[i8],
    m: usize,
    w: &PackedI8,
    scales: &[f32],
    y: &mut [f32],
    scratch: &mut Vec<u8>,
) {
    assert_eq!(q.len(), m * w.k, "gemm_i8: activations");
    pack_rows(w.isa, q, m, w.k, scratch);
    gemm_packed(scratch, m, w, scales, y);
}

/// [`gemm_i8`] on rows already packed by [`pack_rows`] (or [`quantize_pack`]).
pub fn gemm_packed(ap: &[u8], m: usize, w: &PackedI8, scales: &[f32], y: &mut [f32]) {
    let (n, kq) = (w.n, w.kq);
    let mr = w.isa.mr();
    assert_eq!(
        ap.len(),
        m.div_ceil(mr) * kq * mr * 4,
        "gemm_packed: packed rows"
    );
    assert_eq!(y.len(), m * n, "gemm_packed: output size");
    assert!(
        scales.len() == 1 || scales.len() == m,
        "gemm_packed: scales"
    );
    if m == 0 || n == 0 {
        return;
    }
    if kq == 0 {
        // No k: every sum is zero; the rescale still adds the bias.
        for (row, yr) in y.chunks_exact_mut(n).enumerate() {
            let s = if scales.len() > 1 {
                scales[row]
            } else {
                scales[0]
            };
            for (j, v) in yr.iter_mut().enumerate() {
                *v = finish(0, w.corr[j], w.scale[j], s, w.bias.as_ref().map(|b| b[j]));
            }
        }
        return;
    }
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    let run_simd = w.isa.available();
    for (b, ap) in ap.chunks_exact(kq * mr * 4).enumerate() {
        let r0 = b * mr;
        let rows = mr.min(m - r0);
        for p in 0..w.panels() {
            let t = Tile { ap, r0, rows, p };
            match w.isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: AVX-512BW was checked by `available`; the kernel asserts the
                // slices' lengths before any raw access.
                I8Isa::Avx512bw if run_simd => unsafe { x86::kernel_avx512(w, scales, y, t) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for AVX2.
                I8Isa::Avx2 if run_simd => unsafe { x86::kernel_avx2(w, scales, y, t) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for AVX-512 VNNI.
                I8Isa::Avx512Vnni if run_simd => unsafe { x86::kernel_avx512vnni(w, scales, y, t) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: as above, for AVX-VNNI.
                I8Isa::AvxVnni if run_simd => unsafe { x86::kernel_avxvnni(w, scales, y, t) },
                _ => kernel_scalar(w, scales, y, t),
            }
        }
    }
}

/// `qops::DynQuant`'s quantisation of `x [m, k]` (per row, or over the whole tensor) straight
/// into [`pack_rows`]'s layout for `isa`, in one pass per row: the same bytes and scales as
/// `quantize_rows` followed by `pack_rows` (tested). AVX-512 or AVX2 where the CPU has it.
pub fn quantize_pack(
    isa: I8Isa,
    x: &[f32],
    m: usize,
    k: usize,
    per_token: bool,
    scales: &mut Vec<f32>,
    out: &mut Vec<u8>,
) {
    assert_eq!(
        x.len(),
        m * k,
        "quantize_pack: {} values for {m} x {k}",
        x.len()
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bw") {
        // SAFETY: AVX-512F/BW are present (checked just above).
        return unsafe { x86::quantize_pack_avx512(isa, x, m, k, per_token, scales, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked just above).
        return unsafe { x86::quantize_pack_avx2(isa, x, m, k, per_token, scales, out) };
    }
    quantize_pack_scalar(isa, x, m, k, per_token, scales, out);
}

/// The reference of [`quantize_pack`]: `quantize_rows` then [`pack_rows`].
fn quantize_pack_scalar(
    isa: I8Isa,
    x: &[f32],
    m: usize,
    k: usize,
    per_token: bool,
    scales: &mut Vec<f32>,
    out: &mut Vec<u8>,
) {
    let mut q = vec![0i8; x.len()];
    scales.clear();
    scales.resize(if per_token { m } else { 1 }, 0.0);
    super::quant::quantize_rows(x, &mut q, k.max(1), per_token, scales);
    pack_rows(isa, &q, m, k, out);
}

/// The store every kernel shares: `((acc - corr) as f32 * scale) * s (+ bias)`, as separate
/// multiplications and an addition (no fused multiply-add), so all kernels agree bit for bit.
#[inline(always)]
fn finish(acc: i32, corr: i32, scale: f32, s: f32, bias: Option<f32>) -> f32 {
    let v = ((acc - corr) as f32 * scale) * s;
    match bias {
        Some(b) => v + b,
        None => v,
    }
}

fn kernel_scalar(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
    let (n, kq, nr, mr) = (w.n, w.kq, w.isa.nr(), w.isa.mr());
    let panel = w.panel(t.p);
    let cols = nr.min(n - t.p * nr);
    for r in 0..t.rows {
        let row = t.r0 + r;
        let s = if scales.len() > 1 {
            scales[row]
        } else {
            scales[0]
        };
        for c in 0..cols {
            let mut acc = 0i32;
            for q in 0..kq {
                for b in 0..4 {
                    acc += i32::from(t.ap[(q * mr + r) * 4 + b])
                        * i32::from(panel[(q * nr + c) * 4 + b]);
                }
            }
            let j = t.p * nr + c;
            y[row * n + j] = finish(acc, w.corr[j], w.scale[j], s, w.bias.as_ref().map(|b| b[j]));
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{PackedI8, Tile};
    use std::arch::x86_64::*;

    /// The activation quad (4 bytes) of micro-row `r` at k-quad `q` of a packed row block,
    /// as an i32.
    ///
    /// # Safety
    /// `(q * mr + r) * 4 + 4 <= ap.len()` (the callers assert the block's length).
    #[inline(always)]
    unsafe fn quad(ap: &[u8], mr: usize, q: usize, r: usize) -> i32 {
        // SAFETY: in bounds by the contract; unaligned read of 4 bytes.
        unsafe { (ap.as_ptr().add((q * mr + r) * 4) as *const i32).read_unaligned() }
    }

    /// What every ISA's [`super::quantize_pack`] shares (inlined into each, so the closures
    /// compile with its features): the scales, the output's layout and the scalar tails.
    /// Vectors are `4 * Q` values; `abs_lanes(v)` folds the whole vectors of `v` into lane
    /// maxima of `|v|` (the rest of the 16 lanes zero), `quantize(src, s)` quantises one
    /// vector by the scale `s` into `Q` quads of `u = q + 128`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn quantize_pack_with<const Q: usize>(
        isa: super::I8Isa,
        x: &[f32],
        m: usize,
        k: usize,
        per_token: bool,
        scales: &mut Vec<f32>,
        out: &mut Vec<u8>,
        abs_lanes: impl Fn(&[f32]) -> [f32; 16],
        quantize: impl Fn(&[f32], f32) -> [u32; 4],
    ) {
        use super::super::quant::ROUND_MAGIC;
        let (w, mr, kq) = (4 * Q, isa.mr(), k.div_ceil(4));
        assert_eq!(x.len(), m * k);
        // `max |v|` as the scalar reference folds it: a NaN never wins (the SIMD running
        // maximum is `max_ps`'s second operand, which it returns when the first is NaN).
        let abs_max = |v: &[f32]| -> f32 {
            let nv = v.len() / w * w;
            abs_lanes(&v[..nv])
                .iter()
                .chain(&v[nv..])
                .fold(0f32, |m, &a| {
                    let a = a.abs();
                    if a > m {
                        a
                    } else {
                        m
                    }
                })
        };
        scales.clear();
        if per_token {
            scales.extend(
                x.chunks_exact(k.max(1))
                    .map(|r| abs_max(r).max(1e-12) / 127.0),
            );
            scales.resize(m, 1e-12 / 127.0);
        } else {
            scales.push(abs_max(x).max(1e-12) / 127.0);
        }
        let blocks = m.div_ceil(mr);
        out.clear();
        out.resize(blocks * kq * mr * 4, 0);
        if k == 0 || m == 0 {
            return;
        }
        let nv = k / w * w;
        for (b, block) in out.chunks_exact_mut(kq * mr * 4).enumerate() {
            for r in 0..mr {
                let row = (b * mr + r).min(m - 1);
                let s = if per_token { scales[row] } else { scales[0] };
                let src = &x[row * k..(row + 1) * k];
                for i in (0..nv).step_by(w) {
                    let quads = quantize(&src[i..i + w], s);
                    for (j, qd) in quads.iter().take(Q).enumerate() {
                        let at = ((i / 4 + j) * mr + r) * 4;
                        block[at..at + 4].copy_from_slice(&qd.to_ne_bytes());
                    }
                }
                for kk in nv..k {
                    let v = ((src[kk] / s) + ROUND_MAGIC) - ROUND_MAGIC;
                    let q = v.clamp(-127.0, 127.0) as i8;
                    block[((kk / 4) * mr + r) * 4 + kk % 4] = (q as u8) ^ 0x80;
                }
                for kk in k..kq * 4 {
                    block[((kk / 4) * mr + r) * 4 + kk % 4] = 128;
                }
            }
        }
    }

    /// [`super::quantize_pack`] with 512-bit vectors.
    ///
    /// # Safety
    /// AVX-512F and AVX-512BW must be available.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn quantize_pack_avx512(
        isa: super::I8Isa,
        x: &[f32],
        m: usize,
        k: usize,
        per_token: bool,
        scales: &mut Vec<f32>,
        out: &mut Vec<u8>,
    ) {
        use super::super::quant::ROUND_MAGIC;
        let magic = _mm512_set1_ps(ROUND_MAGIC);
        let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
        let flip = _mm_set1_epi8(-128);
        let abs_lanes = |v: &[f32]| -> [f32; 16] {
            let mut acc = _mm512_setzero_ps();
            for i in (0..v.len()).step_by(16) {
                // SAFETY: v holds whole vectors of 16.
                let a = _mm512_abs_ps(unsafe { _mm512_loadu_ps(v.as_ptr().add(i)) });
                acc = _mm512_max_ps(a, acc);
            }
            let mut lanes = [0f32; 16];
            // SAFETY: 16 f32.
            unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
            lanes
        };
        let quantize = |src: &[f32], s: f32| -> [u32; 4] {
            // SAFETY: src holds 16 f32 (one vector).
            let v = unsafe { _mm512_loadu_ps(src.as_ptr()) };
            let rq = _mm512_sub_ps(
                _mm512_add_ps(_mm512_div_ps(v, _mm512_set1_ps(s)), magic),
                magic,
            );
            // Integral and in [-127, 127] after the clamp: exact conversions.
            let qi = _mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(rq, lo), hi));
            let bytes = _mm_xor_si128(_mm512_cvtepi32_epi8(qi), flip);
            let mut quads = [0u32; 4];
            // SAFETY: `quads` holds 16 bytes.
            unsafe { _mm_storeu_si128(quads.as_mut_ptr() as *mut __m128i, bytes) };
            quads
        };
        quantize_pack_with::<4>(isa, x, m, k, per_token, scales, out, abs_lanes, quantize);
    }

    /// [`super::quantize_pack`] with 256-bit vectors: the same arithmetic as the scalar
    /// reference (a division by the scale, the magic-number round half to even, the clamp),
    /// so the same bytes and scales (tested against it), with no intermediate buffer.
    ///
    /// # Safety
    /// AVX2 must be available.
    #[target_feature(enable = "avx2")]
    pub unsafe fn quantize_pack_avx2(
        isa: super::I8Isa,
        x: &[f32],
        m: usize,
        k: usize,
        per_token: bool,
        scales: &mut Vec<f32>,
        out: &mut Vec<u8>,
    ) {
        use super::super::quant::ROUND_MAGIC;
        let magic = _mm256_set1_ps(ROUND_MAGIC);
        let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
        let flip = _mm_set1_epi8(-128);
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
        let abs_lanes = |v: &[f32]| -> [f32; 16] {
            let mut acc = _mm256_setzero_ps();
            for i in (0..v.len()).step_by(8) {
                // SAFETY: v holds whole vectors of 8.
                let a = _mm256_and_ps(unsafe { _mm256_loadu_ps(v.as_ptr().add(i)) }, abs_mask);
                acc = _mm256_max_ps(a, acc);
            }
            let mut lanes = [0f32; 16];
            // SAFETY: the first 8 of 16 f32.
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
            lanes
        };
        let quantize = |src: &[f32], s: f32| -> [u32; 4] {
            // SAFETY: src holds 8 f32 (one vector).
            let v = unsafe { _mm256_loadu_ps(src.as_ptr()) };
            let rq = _mm256_sub_ps(
                _mm256_add_ps(_mm256_div_ps(v, _mm256_set1_ps(s)), magic),
                magic,
            );
            // Integral and in [-127, 127] after the clamp: exact conversions, and the
            // saturating packs to i16 and i8 change nothing.
            let qi = _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(rq, lo), hi));
            let w16 = _mm_packs_epi32(
                _mm256_castsi256_si128(qi),
                _mm256_extracti128_si256::<1>(qi),
            );
            let bytes = _mm_xor_si128(_mm_packs_epi16(w16, w16), flip);
            let two = _mm_cvtsi128_si64(bytes) as u64;
            [two as u32, (two >> 32) as u32, 0, 0]
        };
        quantize_pack_with::<2>(isa, x, m, k, per_token, scales, out, abs_lanes, quantize);
    }

    /// 12 x 32 tile: per k-quad two 16-column weight vectors, 12 broadcast activation quads,
    /// `vpmaddubsw` then `vpmaddwd` by ones into 24 i32 accumulators.
    ///
    /// # Safety
    /// AVX-512BW must be available; `w.isa` is `Avx512bw` (NR = 32, MR = 12).
    #[target_feature(enable = "avx512f,avx512bw")]
    pub unsafe fn kernel_avx512(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        // SAFETY: the features `tile512::<false>` uses are enabled here.
        unsafe { tile512::<false>(w, scales, y, t) }
    }

    /// The same tile with one `vpdpbusd` per 16 columns and k-quad (full 8-bit weights).
    ///
    /// # Safety
    /// AVX-512BW and AVX-512 VNNI must be available; `w.isa` is `Avx512Vnni`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn kernel_avx512vnni(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        // SAFETY: the features `tile512::<true>` uses are enabled here.
        unsafe { tile512::<true>(w, scales, y, t) }
    }

    /// The 12 x 32 tile's body, inlined into a caller that enables its instructions.
    ///
    /// # Safety
    /// AVX-512F/BW (and AVX-512 VNNI when `VNNI`) must be enabled in the caller; the packing
    /// has NR = 32, MR = 12.
    #[inline(always)]
    unsafe fn tile512<const VNNI: bool>(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        const MR: usize = 12;
        const NR: usize = 32;
        let (n, kq) = (w.n, w.kq);
        assert!(w.isa.nr() == NR && w.isa.mr() == MR && t.rows >= 1 && t.rows <= MR);
        assert!(w.isa.full_weights() == VNNI);
        assert!(t.ap.len() >= kq * MR * 4);
        assert!((t.r0 + t.rows) * n <= y.len());
        assert!(scales.len() == 1 || scales.len() >= t.r0 + t.rows);
        let panel = w.panel(t.p);
        assert!(panel.len() >= kq * NR * 4);
        let ones = _mm512_set1_epi16(1);
        let mut acc = [[_mm512_setzero_si512(); 2]; MR];
        let wp = panel.as_ptr();
        for q in 0..kq {
            // SAFETY: q < kq and the panel holds kq * NR * 4 bytes (asserted).
            let (w0, w1) = unsafe {
                (
                    _mm512_loadu_si512(wp.add(q * NR * 4) as *const _),
                    _mm512_loadu_si512(wp.add(q * NR * 4 + 64) as *const _),
                )
            };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                // SAFETY: q < kq, r < MR: within the block (asserted).
                let a = _mm512_set1_epi32(unsafe { quad(t.ap, MR, q, r) });
                if VNNI {
                    acc_r[0] = _mm512_dpbusd_epi32(acc_r[0], a, w0);
                    acc_r[1] = _mm512_dpbusd_epi32(acc_r[1], a, w1);
                } else {
                    let p0 = _mm512_madd_epi16(_mm512_maddubs_epi16(a, w0), ones);
                    let p1 = _mm512_madd_epi16(_mm512_maddubs_epi16(a, w1), ones);
                    acc_r[0] = _mm512_add_epi32(acc_r[0], p0);
                    acc_r[1] = _mm512_add_epi32(acc_r[1], p1);
                }
            }
        }
        let c0 = t.p * NR;
        let cols = NR.min(n - c0);
        let mask = |c: usize| -> __mmask16 {
            if c >= 16 {
                0xffff
            } else {
                ((1u32 << c) - 1) as u16
            }
        };
        let masks = [mask(cols), mask(cols.saturating_sub(16))];
        // SAFETY: corr / scale / bias are padded to whole panels: c0 + 32 values exist.
        let (corr, scale) = unsafe {
            (
                [
                    _mm512_loadu_si512(w.corr.as_ptr().add(c0) as *const _),
                    _mm512_loadu_si512(w.corr.as_ptr().add(c0 + 16) as *const _),
                ],
                [
                    _mm512_loadu_ps(w.scale.as_ptr().add(c0)),
                    _mm512_loadu_ps(w.scale.as_ptr().add(c0 + 16)),
                ],
            )
        };
        // SAFETY: as above.
        let bias = w.bias.as_ref().map(|b| unsafe {
            [
                _mm512_loadu_ps(b.as_ptr().add(c0)),
                _mm512_loadu_ps(b.as_ptr().add(c0 + 16)),
            ]
        });
        for (r, acc_r) in acc.iter().enumerate().take(t.rows) {
            let row = t.r0 + r;
            let s = _mm512_set1_ps(if scales.len() > 1 {
                scales[row]
            } else {
                scales[0]
            });
            for h in 0..2 {
                let f = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc_r[h], corr[h]));
                let mut v = _mm512_mul_ps(_mm512_mul_ps(f, scale[h]), s);
                if let Some(b) = bias {
                    v = _mm512_add_ps(v, b[h]);
                }
                // SAFETY: the masked lanes are columns c0 + 16 h .. of row `row`, below n
                // (the mask), in bounds of y (asserted).
                unsafe {
                    _mm512_mask_storeu_ps(y.as_mut_ptr().add(row * n + c0 + 16 * h), masks[h], v)
                };
            }
        }
    }

    /// 4 x 16 tile with 256-bit vectors: per k-quad two 8-column weight vectors, 4 broadcast
    /// activation quads, 8 accumulators.
    ///
    /// # Safety
    /// AVX2 must be available; `w.isa` is `Avx2` (NR = 16, MR = 4).
    #[target_feature(enable = "avx2")]
    pub unsafe fn kernel_avx2(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        // SAFETY: the features `tile256::<false>` uses are enabled here.
        unsafe { tile256::<false>(w, scales, y, t) }
    }

    /// The same tile with one `vpdpbusd` (AVX-VNNI) per 8 columns and k-quad (full 8-bit
    /// weights).
    ///
    /// # Safety
    /// AVX2 and AVX-VNNI must be available; `w.isa` is `AvxVnni`.
    #[target_feature(enable = "avx2,avxvnni")]
    pub unsafe fn kernel_avxvnni(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        // SAFETY: the features `tile256::<true>` uses are enabled here.
        unsafe { tile256::<true>(w, scales, y, t) }
    }

    /// The 4 x 16 tile's body, inlined into a caller that enables its instructions.
    ///
    /// # Safety
    /// AVX2 (and AVX-VNNI when `VNNI`) must be enabled in the caller; the packing has NR = 16,
    /// MR = 4.
    #[inline(always)]
    unsafe fn tile256<const VNNI: bool>(w: &PackedI8, scales: &[f32], y: &mut [f32], t: Tile) {
        const MR: usize = 4;
        const NR: usize = 16;
        let (n, kq) = (w.n, w.kq);
        assert!(w.isa.nr() == NR && w.isa.mr() == MR && t.rows >= 1 && t.rows <= MR);
        assert!(w.isa.full_weights() == VNNI);
        assert!(t.ap.len() >= kq * MR * 4);
        assert!((t.r0 + t.rows) * n <= y.len());
        assert!(scales.len() == 1 || scales.len() >= t.r0 + t.rows);
        let panel = w.panel(t.p);
        assert!(panel.len() >= kq * NR * 4);
        let ones = _mm256_set1_epi16(1);
        let mut acc = [[_mm256_setzero_si256(); 2]; MR];
        let wp = panel.as_ptr();
        for q in 0..kq {
            // SAFETY: q < kq and the panel holds kq * NR * 4 bytes (asserted).
            let (w0, w1) = unsafe {
                (
                    _mm256_loadu_si256(wp.add(q * NR * 4) as *const _),
                    _mm256_loadu_si256(wp.add(q * NR * 4 + 32) as *const _),
                )
            };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                // SAFETY: q < kq, r < MR: within the block (asserted).
                let a = _mm256_set1_epi32(unsafe { quad(t.ap, MR, q, r) });
                if VNNI {
                    acc_r[0] = _mm256_dpbusd_avx_epi32(acc_r[0], a, w0);
                    acc_r[1] = _mm256_dpbusd_avx_epi32(acc_r[1], a, w1);
                } else {
                    let p0 = _mm256_madd_epi16(_mm256_maddubs_epi16(a, w0), ones);
                    let p1 = _mm256_madd_epi16(_mm256_maddubs_epi16(a, w1), ones);
                    acc_r[0] = _mm256_add_epi32(acc_r[0], p0);
                    acc_r[1] = _mm256_add_epi32(acc_r[1], p1);
                }
            }
        }
        let c0 = t.p * NR;
        let cols = NR.min(n - c0);
        for (r, acc_r) in acc.iter().enumerate().take(t.rows) {
            let row = t.r0 + r;
            let s = _mm256_set1_ps(if scales.len() > 1 {
                scales[row]
            } else {
                scales[0]
            });
            for (h, &acc_h) in acc_r.iter().enumerate() {
                // SAFETY: corr / scale / bias are padded to whole panels.
                let v = unsafe {
                    let corr = _mm256_loadu_si256(w.corr.as_ptr().add(c0 + 8 * h) as *const _);
                    let scale = _mm256_loadu_ps(w.scale.as_ptr().add(c0 + 8 * h));
                    let f = _mm256_cvtepi32_ps(_mm256_sub_epi32(acc_h, corr));
                    let v = _mm256_mul_ps(_mm256_mul_ps(f, scale), s);
                    match &w.bias {
                        Some(b) => _mm256_add_ps(v, _mm256_loadu_ps(b.as_ptr().add(c0 + 8 * h))),
                        None => v,
                    }
                };
                let lo = 8 * h;
                if lo >= cols {
                    break;
                }
                let dst = &mut y[row * n + c0 + lo..row * n + c0 + cols.min(lo + 8)];
                if dst.len() == 8 {
                    // SAFETY: dst holds 8 f32.
                    unsafe { _mm256_storeu_ps(dst.as_mut_ptr(), v) };
                } else {
                    let mut lanes = [0f32; 8];
                    // SAFETY: lanes holds 8 f32.
                    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), v) };
                    dst.copy_from_slice(&lanes[..dst.len()]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [I8Isa; 5] = [
        I8Isa::Scalar,
        I8Isa::Avx2,
        I8Isa::Avx512bw,
        I8Isa::AvxVnni,
        I8Isa::Avx512Vnni,
    ];

    /// The weight a packing for `isa` multiplies by.
    fn packed_weight(isa: I8Isa, w8: i8) -> i8 {
        if isa.full_weights() {
            w8
        } else {
            halve(w8)
        }
    }

    fn noise_i8(n: usize, seed: u32) -> Vec<i8> {
        let mut s = seed.wrapping_mul(747796405).wrapping_add(2891336453);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(747796405).wrapping_add(2891336453);
                (((s >> 16) % 255) as i32 - 127) as i8
            })
            .collect()
    }

    fn noise_f32(n: usize, seed: u32) -> Vec<f32> {
        noise_i8(n, seed)
            .iter()
            .map(|&v| f32::from(v) / 127.0 + 1.5)
            .collect()
    }

    /// The definition, in i64: `sum_k q w` (w7 = w8 / 2 with the scale doubled, or w8 for the
    /// full-weight packings) then the rescale.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        isa: I8Isa,
        q: &[i8],
        m: usize,
        k: usize,
        w8: &[i8],
        ldw: usize,
        n: usize,
        ws: &[f32],
        s: &[f32],
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let mut y = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let acc: i64 = (0..k)
                    .map(|kk| {
                        i64::from(q[i * k + kk]) * i64::from(packed_weight(isa, w8[kk * ldw + j]))
                    })
                    .sum();
                let si = if s.len() > 1 { s[i] } else { s[0] };
                let f = if isa.full_weights() { 1.0 } else { 2.0 };
                let v = ((acc as i32) as f32 * (f * ws[j])) * si;
                y[i * n + j] = bias.map_or(v, |b| v + b[j]);
            }
        }
        y
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        isa: I8Isa,
        q: &[i8],
        m: usize,
        k: usize,
        w8: &[i8],
        ldw: usize,
        n: usize,
        ws: &[f32],
        s: &[f32],
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let p = PackedI8::new(isa, w8, (k, ldw, n), ws, bias);
        let mut y = vec![0f32; m * n];
        gemm_i8(q, m, &p, s, &mut y, &mut Vec::new());
        y
    }

    /// The fused quantise-and-pack gives the bytes and scales of `quantize_rows` then
    /// `pack_rows`, for row counts and widths off the block and vector sizes.
    #[test]
    fn quantize_pack_matches_quantize_then_pack() {
        for (m, k) in [
            (1, 1),
            (5, 7),
            (13, 33),
            (24, 128),
            (25, 290),
            (3, 8),
            (2, 17),
        ] {
            let x: Vec<f32> = noise_f32(m * k, (m + k) as u32)
                .iter()
                .map(|v| (v - 1.5) * 3.0)
                .collect();
            for per_token in [true, false] {
                for isa in ALL {
                    let mut q = vec![0i8; m * k];
                    let mut s1 = vec![0f32; if per_token { m } else { 1 }];
                    crate::runtime::kernels::quant::quantize_rows(
                        &x, &mut q, k, per_token, &mut s1,
                    );
                    let mut p1 = Vec::new();
                    pack_rows(isa, &q, m, k, &mut p1);
                    let (mut s2, mut p2) = (Vec::new(), Vec::new());
                    quantize_pack(isa, &x, m, k, per_token, &mut s2, &mut p2);
                    assert_eq!(s1, s2, "{m}x{k} {per_token} {isa:?}");
                    assert_eq!(p1, p2, "{m}x{k} {per_token} {isa:?}");
                    // each SIMD implementation on its own, whatever the dispatch picks here
                    #[cfg(target_arch = "x86_64")]
                    {
                        type Imp = unsafe fn(
                            I8Isa,
                            &[f32],
                            usize,
                            usize,
                            bool,
                            &mut Vec<f32>,
                            &mut Vec<u8>,
                        );
                        let imps: [(&str, bool, Imp); 2] = [
                            (
                                "avx512",
                                std::arch::is_x86_feature_detected!("avx512bw"),
                                x86::quantize_pack_avx512,
                            ),
                            (
                                "avx2",
                                std::arch::is_x86_feature_detected!("avx2"),
                                x86::quantize_pack_avx2,
                            ),
                        ];
                        for (name, ok, imp) in imps {
                            if !ok {
                                continue;
                            }
                            let (mut s3, mut p3) = (Vec::new(), Vec::new());
                            // SAFETY: the CPU has the implementation's features (checked).
                            unsafe { imp(isa, &x, m, k, per_token, &mut s3, &mut p3) };
                            assert_eq!(s1, s3, "{name} {m}x{k} {per_token} {isa:?}");
                            assert_eq!(p1, p3, "{name} {m}x{k} {per_token} {isa:?}");
                        }
                    }
                }
            }
        }
    }

    /// The panel-parallel weight packing lays out the bytes and column sums of the plain
    /// element loop (k major, the layout's definition), for shapes off the panel and quad
    /// sizes and a row stride wider than n.
    #[test]
    fn weight_packing_matches_the_element_loop() {
        for (k, n, ldw) in [
            (1, 1, 1),
            (7, 5, 9),
            (33, 17, 17),
            (64, 48, 64),
            (290, 100, 131),
        ] {
            let w8: Vec<i8> = (0..k * ldw)
                .map(|i| ((i * 7919 + 13) % 256) as u8 as i8)
                .collect();
            let ws = vec![0.5f32; n];
            for isa in ALL {
                let p = PackedI8::new(isa, &w8, (k, ldw, n), &ws, None);
                let (nr, kq) = (isa.nr(), k.div_ceil(4));
                let mut data = vec![0i8; n.div_ceil(nr) * kq * nr * 4];
                let mut corr = vec![0i32; n.div_ceil(nr) * nr];
                for kk in 0..k {
                    for j in 0..n {
                        let w = packed_weight(isa, w8[kk * ldw + j]);
                        data[(((j / nr) * kq + kk / 4) * nr + j % nr) * 4 + kk % 4] = w;
                        corr[j] += 128 * i32::from(w);
                    }
                }
                assert_eq!(p.data, data, "{k}x{n} (ldw {ldw}) {isa:?}");
                assert_eq!(p.corr, corr, "{k}x{n} (ldw {ldw}) {isa:?}");
            }
        }
    }

    #[test]
    fn halve_rounds_half_to_even() {
        let got: Vec<i8> = [-128i8, -127, -3, -1, 0, 1, 2, 3, 5, 127]
            .iter()
            .map(|&w| halve(w))
            .collect();
        assert_eq!(got, [-64, -64, -2, 0, 0, 0, 1, 2, 2, 64]);
        for w in i8::MIN..=i8::MAX {
            assert_eq!(
                halve(w),
                (f32::from(w) / 2.0).round_ties_even() as i8,
                "{w}"
            );
        }
    }

    /// Hand case: q = [[1, -2, 3]], w8 = [[2], [4], [-6]] (w7 = [1, 2, -3]), ws = 0.5 (doubled:
    /// 1.0), scale 0.25, bias 1: sum = 1 - 4 - 9 = -12, y = -12 * 1.0 * 0.25 + 1 = -2. With the
    /// full weights: sum = 2 - 8 - 18 = -24, y = -24 * 0.5 * 0.25 + 1 = -2.
    #[test]
    fn hand_case() {
        for isa in ALL {
            let y = run(
                isa,
                &[1, -2, 3],
                1,
                3,
                &[2, 4, -6],
                1,
                1,
                &[0.5],
                &[0.25],
                Some(&[1.0]),
            );
            if isa.available() || isa == I8Isa::Scalar {
                assert_eq!(y, [-2.0], "{isa:?}");
            }
        }
    }

    /// Every kernel equals the scalar reference bit for bit, and both the i64 definition,
    /// across tile and panel edges, k not a multiple of 4, padding columns, per-token and
    /// per-tensor scales, with and without bias.
    #[test]
    fn kernels_match_reference() {
        let shapes = [
            (1, 1, 1, 1),
            (3, 7, 5, 5),
            (13, 64, 33, 40),
            (25, 130, 70, 70),
            (12, 256, 32, 48),
            (40, 384, 100, 100),
        ];
        for (m, k, n, ldw) in shapes {
            let q = noise_i8(m * k, (m * k) as u32);
            let w8 = noise_i8(k * ldw, (k * ldw + 1) as u32);
            let ws: Vec<f32> = noise_f32(ldw, 3).iter().map(|v| v * 0.01).collect();
            let b = noise_f32(n, 5);
            for s in [
                noise_f32(m, 7).iter().map(|v| v * 0.02).collect::<Vec<_>>(),
                vec![0.03],
            ] {
                for bias in [None, Some(&b[..])] {
                    let want = naive(I8Isa::Scalar, &q, m, k, &w8, ldw, n, &ws, &s, bias);
                    let reference = run(I8Isa::Scalar, &q, m, k, &w8, ldw, n, &ws, &s, bias);
                    assert_eq!(reference, want, "scalar {m}x{k}x{n}");
                    for isa in &ALL[1..] {
                        let isa = *isa;
                        let want = naive(isa, &q, m, k, &w8, ldw, n, &ws, &s, bias);
                        let p = PackedI8::new(isa, &w8, (k, ldw, n), &ws, bias);
                        // the scalar kernel on this packing: the reference for its layout
                        let mut reference = vec![0f32; m * n];
                        let mut ap = Vec::new();
                        pack_rows(isa, &q, m, k, &mut ap);
                        for (b, blk) in ap.chunks_exact(p.kq * isa.mr() * 4).enumerate() {
                            let r0 = b * isa.mr();
                            for pi in 0..p.panels() {
                                let t = Tile {
                                    ap: blk,
                                    r0,
                                    rows: isa.mr().min(m - r0),
                                    p: pi,
                                };
                                kernel_scalar(&p, &s, &mut reference, t);
                            }
                        }
                        assert_eq!(reference, want, "scalar on the {isa:?} packing {m}x{k}x{n}");
                        if !isa.available() {
                            eprintln!("{isa:?} not available on this CPU: not tested here");
                            continue;
                        }
                        let got = run(isa, &q, m, k, &w8, ldw, n, &ws, &s, bias);
                        assert_eq!(got, want, "{isa:?} {m}x{k}x{n}");
                    }
                }
            }
        }
    }

    /// The extremes: every activation +-127 (u = 255 or 1) against every weight +-127
    /// (w7 = +-64), same and opposite signs: a saturating s16 pair would give another sum.
    #[test]
    fn worst_case_does_not_saturate() {
        let (m, k, n) = (4, 96, 32);
        for (qa, wa) in [
            (127i8, 127i8),
            (127, -127),
            (-127, 127),
            (-127, -127),
            (127, -128),
        ] {
            let q = vec![qa; m * k];
            let w8 = vec![wa; k * n];
            let ws = vec![1.0; n];
            for isa in ALL {
                let want = naive(isa, &q, m, k, &w8, n, n, &ws, &[1.0], None);
                let f = if isa.full_weights() { 1.0 } else { 2.0 };
                assert_eq!(
                    want[0],
                    f32::from(qa) * f32::from(packed_weight(isa, wa)) * f * k as f32
                );
                if isa.available() {
                    assert_eq!(
                        run(isa, &q, m, k, &w8, n, n, &ws, &[1.0], None),
                        want,
                        "{isa:?} {qa} {wa}"
                    );
                }
            }
        }
    }
}
