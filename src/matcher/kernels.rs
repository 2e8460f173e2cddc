//! Cosine top-k kernels over one block of queries. Each kernel vectorises across pixels (a
//! planar map gives each channel's pixels contiguously), keeps the block's accumulators in
//! registers (the block size is a const generic, so loops unroll), and inserts into the
//! per-query top-k only the lanes that beat the current k-th score. The scalar kernel is both
//! the fallback and the reference: SIMD kernels run exactly its operations, in its order.

use super::{insert, DescMap, Isa, Match, BLOCK};

/// Scores every pixel of `map` for the `nb` normalised queries in `q` (`[nb, C]`) and merges
/// them into `results` (`[nb, k]`, best first). Returns false if the map has a non-finite
/// value (its squared norm at some pixel is not finite).
pub(super) fn block(
    isa: Isa,
    map: &DescMap,
    q: &[f32],
    nb: usize,
    k: usize,
    results: &mut [Match],
) -> bool {
    debug_assert!((1..=BLOCK).contains(&nb));
    debug_assert_eq!(q.len(), nb * map.channels());
    debug_assert_eq!(results.len(), nb * k);
    macro_rules! by_nb {
        ($f:ident) => {
            match nb {
                1 => $f::<1>(map, q, k, results),
                2 => $f::<2>(map, q, k, results),
                3 => $f::<3>(map, q, k, results),
                4 => $f::<4>(map, q, k, results),
                5 => $f::<5>(map, q, k, results),
                6 => $f::<6>(map, q, k, results),
                7 => $f::<7>(map, q, k, results),
                _ => $f::<8>(map, q, k, results),
            }
        };
    }
    match isa {
        Isa::Scalar => by_nb!(scalar_all),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => by_nb!(avx2_all),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => by_nb!(avx512_all),
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => by_nb!(neon_all),
        #[allow(unreachable_patterns)]
        _ => by_nb!(scalar_all),
    }
}

fn scalar_all<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    scalar_range::<NB>(map, q, k, results, 0, map.pixels())
}

/// The reference: pixels `start..end`, one at a time.
fn scalar_range<const NB: usize>(
    map: &DescMap,
    q: &[f32],
    k: usize,
    results: &mut [Match],
    start: usize,
    end: usize,
) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let mut finite = true;
    for p in start..end {
        let mut acc = [0.0f32; NB];
        let mut nrm = 0.0f32;
        for ch in 0..c {
            let t = data[ch * hw + p];
            nrm = t.mul_add(t, nrm);
            for (b, a) in acc.iter_mut().enumerate() {
                *a = q[b * c + ch].mul_add(t, *a);
            }
        }
        finite &= nrm <= f32::MAX;
        let inv = if nrm > 0.0 { 1.0 / nrm.sqrt() } else { 0.0 };
        for (b, a) in acc.iter().enumerate() {
            insert(&mut results[b * k..(b + 1) * k], p as u32, a * inv);
        }
    }
    finite
}

#[cfg(target_arch = "x86_64")]
fn avx2_all<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    debug_assert!(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"));
    // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx2Fma` when the CPU reports AVX2 and FMA.
    unsafe { avx2::<NB>(map, q, k, results) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    use std::arch::x86_64::*;
    const L: usize = 8;
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let body = hw - hw % L;
    let mut finite = true;
    let zero = _mm256_setzero_ps();
    let one = _mm256_set1_ps(1.0);
    let max = _mm256_set1_ps(f32::MAX);
    let mut lanes = [0.0f32; L];
    let mut p = 0;
    while p < body {
        let mut acc = [zero; NB];
        let mut nrm = zero;
        for ch in 0..c {
            // SAFETY: ch < c and p + L <= hw, so the 8 floats at ch * hw + p lie inside
            // `data`, whose length DescMap::new checked to be c * hw.
            let t = _mm256_loadu_ps(data.as_ptr().add(ch * hw + p));
            nrm = _mm256_fmadd_ps(t, t, nrm);
            for (b, a) in acc.iter_mut().enumerate() {
                // SAFETY: b < NB = nb and ch < c, inside `q` of length nb * c.
                let qv = _mm256_broadcast_ss(&*q.as_ptr().add(b * c + ch));
                *a = _mm256_fmadd_ps(qv, t, *a);
            }
        }
        finite &= _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(nrm, max)) == 0xff;
        let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(nrm, zero);
        let inv = _mm256_and_ps(_mm256_div_ps(one, _mm256_sqrt_ps(nrm)), pos);
        for (b, a) in acc.iter().enumerate() {
            let s = _mm256_mul_ps(*a, inv);
            let top = &mut results[b * k..(b + 1) * k];
            let thr = _mm256_set1_ps(top[k - 1].score);
            if _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(s, thr)) != 0 {
                _mm256_storeu_ps(lanes.as_mut_ptr(), s);
                for (l, &v) in lanes.iter().enumerate() {
                    insert(top, (p + l) as u32, v);
                }
            }
        }
        p += L;
    }
    finite & scalar_range::<NB>(map, q, k, results, body, hw)
}

#[cfg(target_arch = "x86_64")]
fn avx512_all<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    debug_assert!(is_x86_feature_detected!("avx512f"));
    // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx512` when the CPU reports AVX-512F.
    unsafe { avx512::<NB>(map, q, k, results) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn avx512<const NB: usize>(
    map: &DescMap,
    q: &[f32],
    k: usize,
    results: &mut [Match],
) -> bool {
    use std::arch::x86_64::*;
    const L: usize = 16;
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let body = hw - hw % L;
    let mut finite = true;
    let zero = _mm512_setzero_ps();
    let one = _mm512_set1_ps(1.0);
    let max = _mm512_set1_ps(f32::MAX);
    let mut lanes = [0.0f32; L];
    let mut p = 0;
    while p < body {
        let mut acc = [zero; NB];
        let mut nrm = zero;
        for ch in 0..c {
            // SAFETY: ch < c and p + L <= hw, so the 16 floats at ch * hw + p lie inside
            // `data`, whose length DescMap::new checked to be c * hw.
            let t = _mm512_loadu_ps(data.as_ptr().add(ch * hw + p));
            nrm = _mm512_fmadd_ps(t, t, nrm);
            for (b, a) in acc.iter_mut().enumerate() {
                // SAFETY: b < NB = nb and ch < c, inside `q` of length nb * c.
                let qv = _mm512_set1_ps(*q.get_unchecked(b * c + ch));
                *a = _mm512_fmadd_ps(qv, t, *a);
            }
        }
        finite &= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(nrm, max) == 0xffff;
        let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(nrm, zero);
        let inv = _mm512_maskz_div_ps(pos, one, _mm512_sqrt_ps(nrm));
        for (b, a) in acc.iter().enumerate() {
            let s = _mm512_mul_ps(*a, inv);
            let top = &mut results[b * k..(b + 1) * k];
            let thr = _mm512_set1_ps(top[k - 1].score);
            if _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, thr) != 0 {
                _mm512_storeu_ps(lanes.as_mut_ptr(), s);
                for (l, &v) in lanes.iter().enumerate() {
                    insert(top, (p + l) as u32, v);
                }
            }
        }
        p += L;
    }
    finite & scalar_range::<NB>(map, q, k, results, body, hw)
}

#[cfg(target_arch = "aarch64")]
fn neon_all<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    debug_assert!(std::arch::is_aarch64_feature_detected!("neon"));
    // SAFETY: `Matcher::with_isa` only accepts `Isa::Neon` when the CPU reports NEON.
    unsafe { neon::<NB>(map, q, k, results) }
}

#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
unsafe fn neon<const NB: usize>(map: &DescMap, q: &[f32], k: usize, results: &mut [Match]) -> bool {
    use std::arch::aarch64::*;
    const L: usize = 4;
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let body = hw - hw % L;
    let mut finite = true;
    let zero = vdupq_n_f32(0.0);
    let one = vdupq_n_f32(1.0);
    let max = vdupq_n_f32(f32::MAX);
    let mut lanes = [0.0f32; L];
    let mut p = 0;
    while p < body {
        let mut acc = [zero; NB];
        let mut nrm = zero;
        for ch in 0..c {
            // SAFETY: ch < c and p + L <= hw, so the 4 floats at ch * hw + p lie inside
            // `data`, whose length DescMap::new checked to be c * hw.
            let t = vld1q_f32(data.as_ptr().add(ch * hw + p));
            // vfmaq_f32(a, b, c) = a + b * c, fused: the scalar mul_add.
            nrm = vfmaq_f32(nrm, t, t);
            for (b, a) in acc.iter_mut().enumerate() {
                // SAFETY: b < NB = nb and ch < c, inside `q` of length nb * c.
                let qv = vdupq_n_f32(*q.get_unchecked(b * c + ch));
                *a = vfmaq_f32(*a, qv, t);
            }
        }
        finite &= vminvq_u32(vcleq_f32(nrm, max)) == u32::MAX;
        let pos = vcgtq_f32(nrm, zero);
        let inv = vbslq_f32(pos, vdivq_f32(one, vsqrtq_f32(nrm)), zero);
        for (b, a) in acc.iter().enumerate() {
            let s = vmulq_f32(*a, inv);
            let top = &mut results[b * k..(b + 1) * k];
            let thr = vdupq_n_f32(top[k - 1].score);
            if vmaxvq_u32(vcgtq_f32(s, thr)) != 0 {
                vst1q_f32(lanes.as_mut_ptr(), s);
                for (l, &v) in lanes.iter().enumerate() {
                    insert(top, (p + l) as u32, v);
                }
            }
        }
        p += L;
    }
    finite & scalar_range::<NB>(map, q, k, results, body, hw)
}
