//! The int8 graphs' activation-side kernels over slices: symmetric dynamic quantisation of f32
//! rows (`q = round_half_even(x / scale)`, `scale = max(max|x|, 1e-12) / 127`) and the
//! rescale of int32 accumulators back to f32 (`((acc * wscale) * scale) + bias`), each
//! compiled for the baseline and for AVX2 beside the scalar reference. The tract ops that use
//! them are [`crate::runtime::ops::qops`].

/// `1.5 * 2^23`: adding and subtracting it rounds an f32 of magnitude below 2^22 to the
/// nearest integer, ties to even (IEEE default rounding), in plain arithmetic that
/// vectorises (`f32::round_ties_even` is a libm call on baseline x86-64).
pub(crate) const ROUND_MAGIC: f32 = 12_582_912.0;

/// One row of the dynamic quantisation: quantises `x` into `q` with `scale`.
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

/// One row of the rescale.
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

pub use imp::{quantize_rows, quantize_rows_scalar, rescale_rows, rescale_rows_scalar};

/// The kernels, compiled once for the baseline and once for AVX2 (the same code, which the
/// compiler vectorises 4 or 8 lanes wide); chosen by CPU features at run time.
mod imp {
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

    pub fn quantize_rows(x: &[f32], q: &mut [i8], k: usize, per_token: bool, scales: &mut [f32]) {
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

#[cfg(test)]
mod tests {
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
