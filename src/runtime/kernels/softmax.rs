//! The row softmax of fused attention over slices: `exp(scale * x - max)` in place with the
//! reciprocal of each row's sum, AVX-512 (16 lanes) beside its scalar reference, which sums in
//! the same 16 lanes so both give the same bits. `exp` is Cody-Waite reduction and a degree-5
//! polynomial (the coefficients tract uses).

use super::sgemm::Isa;

/// `exp` on `x <= 0` (clamped below at [`EXP_FLOOR`], where it is still a normal float):
/// Cody-Waite reduction by ln 2 and a degree-5 polynomial on the remainder.
const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
const EXP_POLY: [f32; 6] = [
    8.297_654e-3,
    4.191_538_2e-2,
    1.666_757_5e-1,
    4.999_889_5e-1,
    9.999_997e-1,
    1.000_000_1,
];
const EXP_FLOOR: f32 = -87.0;
/// Lanes of the vector kernel (the scalar reference sums in the same 16 lanes).
const LANES: usize = 16;

/// The scalar reference of the vector `exp`, operation for operation.
pub fn exp_scalar(x: f32) -> f32 {
    let x = x.max(EXP_FLOOR);
    let kf = (x * LOG2E).round_ties_even();
    let r = (-kf).mul_add(LN2_HI, x);
    let r = (-kf).mul_add(LN2_LO, r);
    let q = EXP_POLY[1..]
        .iter()
        .fold(EXP_POLY[0], |q, &c| q.mul_add(r, c));
    q * 2f32.powi(kf as i32)
}

/// Softmax of `scale * x` along each `n`-long row of `block`, unnormalised: each row becomes
/// `exp(scale * x - max)` and `inv[row]` gets the reciprocal of its sum.
pub fn softmax_rows(isa: Isa, block: &mut [f32], n: usize, scale: f32, inv: &mut [f32]) {
    assert_eq!(
        block.len(),
        n * inv.len(),
        "softmax_rows: block is not rows x n"
    );
    for (row, inv) in block.chunks_exact_mut(n).zip(inv.iter_mut()) {
        let sum = match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx512` is only set where AVX-512F was detected (sgemm's
            // `swap_matmuls`, and tests that check `Isa::detect` first).
            Isa::Avx512 => unsafe { softmax512::row(row, scale) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa::Avx2` is only set where AVX2 and FMA were detected (the same
            // callers as above).
            Isa::Avx2 => unsafe { softmax256::row(row, scale) },
            _ => softmax_row_scalar(row, scale),
        };
        *inv = sum.recip();
    }
}

/// The scalar reference of one row: the maximum, then `exp` written back and summed in 16
/// lane sums (element i into lane i % 16), added up lane by lane.
pub fn softmax_row_scalar(row: &mut [f32], scale: f32) -> f32 {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x * scale));
    let mut lanes = [0f32; LANES];
    for (i, x) in row.iter_mut().enumerate() {
        *x = exp_scalar(*x * scale - max);
        lanes[i % LANES] += *x;
    }
    lanes.iter().fold(0.0, |s, &l| s + l)
}

#[cfg(target_arch = "x86_64")]
mod softmax512 {
    use super::{EXP_FLOOR, EXP_POLY, LANES, LN2_HI, LN2_LO, LOG2E};
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp16(x: __m512) -> __m512 {
        let x = _mm512_max_ps(x, _mm512_set1_ps(EXP_FLOOR));
        let kf = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(LOG2E)),
        );
        let r = _mm512_fnmadd_ps(kf, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(kf, _mm512_set1_ps(LN2_LO), r);
        let mut q = _mm512_set1_ps(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(q, kf)
    }

    /// One row of [`super::softmax_row_scalar`], 16 lanes at a time (masked tail).
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn row(row: &mut [f32], scale: f32) -> f32 {
        let n = row.len();
        let p = row.as_mut_ptr();
        let vs = _mm512_set1_ps(scale);
        let tail = n % LANES;
        let tmask: __mmask16 = ((1u32 << tail) - 1) as u16;
        let full = n - tail;
        let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut i = 0;
        // SAFETY (every raw access below): i + 16 <= full <= n for the full vectors; the
        // tail's masked lanes are neither read nor written.
        while i < full {
            let x = unsafe { _mm512_loadu_ps(p.add(i)) };
            vmax = _mm512_max_ps(vmax, _mm512_mul_ps(x, vs));
            i += LANES;
        }
        if tail > 0 {
            let x = unsafe { _mm512_maskz_loadu_ps(tmask, p.add(full)) };
            let y = _mm512_mul_ps(x, vs);
            vmax = _mm512_mask_max_ps(vmax, tmask, vmax, y);
        }
        let max = _mm512_reduce_max_ps(vmax);
        let vm = _mm512_set1_ps(max);
        let mut acc = _mm512_setzero_ps();
        i = 0;
        while i < full {
            let x = unsafe { _mm512_loadu_ps(p.add(i)) };
            let e = exp16(_mm512_sub_ps(_mm512_mul_ps(x, vs), vm));
            unsafe { _mm512_storeu_ps(p.add(i), e) };
            acc = _mm512_add_ps(acc, e);
            i += LANES;
        }
        if tail > 0 {
            let x = unsafe { _mm512_maskz_loadu_ps(tmask, p.add(full)) };
            let e = exp16(_mm512_sub_ps(_mm512_mul_ps(x, vs), vm));
            unsafe { _mm512_mask_storeu_ps(p.add(full), tmask, e) };
            acc = _mm512_mask_add_ps(acc, tmask, acc, e);
        }
        let mut lanes = [0f32; LANES];
        // SAFETY: `lanes` holds 16 floats.
        unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
        lanes.iter().fold(0.0, |s, &l| s + l)
    }
}

#[cfg(target_arch = "x86_64")]
mod softmax256 {
    use super::{EXP_FLOOR, EXP_POLY, LANES, LN2_HI, LN2_LO, LOG2E};
    use std::arch::x86_64::*;

    /// 8 lanes of [`super::exp_scalar`]: the same reduction and polynomial; `2^k` built from
    /// its exponent bits (k is in [-126, 0] for x in [-87, 0], so it is a normal float and
    /// the product rounds as the scalar one does).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp8(x: __m256) -> __m256 {
        let x = _mm256_max_ps(x, _mm256_set1_ps(EXP_FLOOR));
        let kf = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(LOG2E)),
        );
        let r = _mm256_fnmadd_ps(kf, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(kf, _mm256_set1_ps(LN2_LO), r);
        let mut q = _mm256_set1_ps(EXP_POLY[0]);
        for &c in &EXP_POLY[1..] {
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(c));
        }
        let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(kf),
            _mm256_set1_epi32(127),
        ));
        _mm256_mul_ps(q, _mm256_castsi256_ps(bits))
    }

    /// One row of [`super::softmax_row_scalar`], 16 elements (two vectors: lanes 0-7 and
    /// 8-15 of the scalar's lane sums) at a time, then a masked tail.
    ///
    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn row(row: &mut [f32], scale: f32) -> f32 {
        let n = row.len();
        let p = row.as_mut_ptr();
        let vs = _mm256_set1_ps(scale);
        let tail = n % LANES;
        let full = n - tail;
        let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mask = |k: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32(k as i32), idx);
        let (t0, t1) = (mask(tail.min(8)), mask(tail.saturating_sub(8)));
        let ninf = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut vmax = ninf;
        let mut i = 0;
        // SAFETY (every raw access below): i + 16 <= full <= n for the full vectors; the
        // tail's masked lanes are neither read nor written.
        while i < full {
            let (x0, x1) = unsafe { (_mm256_loadu_ps(p.add(i)), _mm256_loadu_ps(p.add(i + 8))) };
            vmax = _mm256_max_ps(vmax, _mm256_mul_ps(x0, vs));
            vmax = _mm256_max_ps(vmax, _mm256_mul_ps(x1, vs));
            i += LANES;
        }
        let tails = if tail > 0 {
            let (x0, x1) = unsafe {
                (
                    _mm256_maskload_ps(p.add(full), t0),
                    _mm256_maskload_ps(p.add(full + 8), t1),
                )
            };
            // masked-off lanes become -inf so they never win the max
            let y0 = _mm256_blendv_ps(ninf, _mm256_mul_ps(x0, vs), _mm256_castsi256_ps(t0));
            let y1 = _mm256_blendv_ps(ninf, _mm256_mul_ps(x1, vs), _mm256_castsi256_ps(t1));
            vmax = _mm256_max_ps(vmax, _mm256_max_ps(y0, y1));
            Some((x0, x1))
        } else {
            None
        };
        let mut m8 = [0f32; 8];
        // SAFETY: `m8` holds 8 floats.
        unsafe { _mm256_storeu_ps(m8.as_mut_ptr(), vmax) };
        let max = m8.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        let vm = _mm256_set1_ps(max);
        let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        i = 0;
        while i < full {
            unsafe {
                let e0 = exp8(_mm256_sub_ps(
                    _mm256_mul_ps(_mm256_loadu_ps(p.add(i)), vs),
                    vm,
                ));
                let e1 = exp8(_mm256_sub_ps(
                    _mm256_mul_ps(_mm256_loadu_ps(p.add(i + 8)), vs),
                    vm,
                ));
                _mm256_storeu_ps(p.add(i), e0);
                _mm256_storeu_ps(p.add(i + 8), e1);
                a0 = _mm256_add_ps(a0, e0);
                a1 = _mm256_add_ps(a1, e1);
            }
            i += LANES;
        }
        if let Some((x0, x1)) = tails {
            let e0 = exp8(_mm256_sub_ps(_mm256_mul_ps(x0, vs), vm));
            let e1 = exp8(_mm256_sub_ps(_mm256_mul_ps(x1, vs), vm));
            unsafe {
                _mm256_maskstore_ps(p.add(full), t0, e0);
                _mm256_maskstore_ps(p.add(full + 8), t1, e1);
            }
            // masked-off lanes add +0 (the sums are >= +0, so unchanged)
            a0 = _mm256_add_ps(a0, _mm256_and_ps(e0, _mm256_castsi256_ps(t0)));
            a1 = _mm256_add_ps(a1, _mm256_and_ps(e1, _mm256_castsi256_ps(t1)));
        }
        let mut lanes = [0f32; LANES];
        // SAFETY: `lanes` holds 16 floats.
        unsafe {
            _mm256_storeu_ps(lanes.as_mut_ptr(), a0);
            _mm256_storeu_ps(lanes.as_mut_ptr().add(8), a1);
        }
        lanes.iter().fold(0.0, |s, &l| s + l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::kernels::testing::noise64 as noise;

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let want = (x as f64).exp();
            let got = exp_scalar(x) as f64;
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 4e-7, "relative error {worst}");
        // Below the floor: exp(-87), not zero, not a denormal.
        assert_eq!(exp_scalar(-1000.0), exp_scalar(EXP_FLOOR));
        assert!(exp_scalar(f32::NEG_INFINITY).is_normal());
    }

    #[test]
    fn softmax_avx512_matches_scalar() {
        if !Isa::Avx512.available() {
            eprintln!("no AVX-512 here: nothing to compare");
            return;
        }
        vector_softmax_matches_scalar(Isa::Avx512);
    }

    #[test]
    fn softmax_avx2_matches_scalar() {
        if !Isa::Avx2.available() {
            eprintln!("no AVX2 + FMA here: nothing to compare");
            return;
        }
        vector_softmax_matches_scalar(Isa::Avx2);
    }

    fn vector_softmax_matches_scalar(isa: Isa) {
        for &n in &[1usize, 7, 8, 9, 15, 16, 17, 24, 25, 130, 768] {
            for &scale in &[0.125f32, 1.0, -0.5] {
                let rows = 3;
                // Spreads wide enough that exp's floor is reached.
                let x: Vec<f32> = noise(rows * n, n as u64).iter().map(|v| v * 60.0).collect();
                let (mut a, mut b) = (x.clone(), x.clone());
                let (mut ia, mut ib) = ([0f32; 3], [0f32; 3]);
                softmax_rows(isa, &mut a, n, scale, &mut ia);
                softmax_rows(Isa::Scalar, &mut b, n, scale, &mut ib);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&a), bits(&b), "n {n} scale {scale}: exp differs");
                assert_eq!(bits(&ia), bits(&ib), "n {n} scale {scale}: sums differ");
                // And it is a softmax: rows sum to one once scaled, against f64.
                for (r, row) in a.chunks(n).enumerate() {
                    let xs = &x[r * n..(r + 1) * n];
                    let m = xs
                        .iter()
                        .map(|&v| (v * scale) as f64)
                        .fold(f64::MIN, f64::max);
                    let z: f64 = xs.iter().map(|&v| ((v * scale) as f64 - m).exp()).sum();
                    for (&p, &v) in row.iter().zip(xs) {
                        let want = ((v * scale) as f64 - m).exp() / z;
                        let got = p as f64 * ia[r] as f64;
                        assert!((got - want).abs() < 1e-6, "n {n}: {got} vs {want}");
                    }
                }
            }
        }
    }
}
