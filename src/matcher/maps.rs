//! Whole cosine maps for a block of queries, for decoders that need more than the top-k
//! (the tracker's peak search). The same arithmetic as the top-k kernels, pixel for pixel
//! (per pixel: fused multiply-adds over channels 0..C for the squared norm and each query's
//! dot product, then the product with `1 / sqrt(norm)`), so a map's argmax is the top-1 of
//! [`Matcher::top_k`](super::Matcher::top_k), bit for bit.
//!
//! One generic body, register-blocked over `V` pixels by the block's queries (8 pixels for
//! AVX2 and NEON) so the compiler vectorises across pixels and keeps every accumulator in a
//! register, compiled once per ISA (`target_feature`); AVX-512 has the same operations in
//! intrinsics (16 pixels a `zmm`: LLVM does not vectorise the generic body at that width).
//! The per-pixel scalar reference is beside them; every variant gives its bits (tested).

use super::{DescMap, Isa, BLOCK};

/// Scores every pixel of `map` for the `nb` (<= [`BLOCK`]) normalised queries in `q`
/// (`[nb, C]`) into `out` (`[nb, H*W]`). Returns false if the map has a non-finite value.
pub(super) fn maps(isa: Isa, map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    debug_assert!((1..=BLOCK).contains(&nb));
    debug_assert_eq!(q.len(), nb * map.channels());
    debug_assert_eq!(out.len(), nb * map.pixels());
    match isa {
        Isa::Scalar => reference(map, q, nb, out),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            debug_assert!(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"));
            // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx2Fma` when the CPU reports
            // AVX2 and FMA.
            unsafe { blocked_avx2(map, q, nb, out) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            debug_assert!(is_x86_feature_detected!("avx512f"));
            // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx512` when the CPU reports
            // AVX-512F.
            unsafe { blocked_avx512(map, q, nb, out) }
        }
        // aarch64 has fused multiply-add in its base ISA: the plain build vectorises (NEON's
        // 32 registers hold 8 queries x 8 pixels of accumulators).
        #[allow(unreachable_patterns)]
        _ => blocked_nb::<8>(map, q, nb, out),
    }
}

/// The reference: one pixel at a time, exactly the top-k scalar kernel's operations.
fn reference(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    (0..map.pixels()).fold(true, |finite, p| pixel(map, q, nb, p, out) & finite)
}

/// Pixel `p` of every query's map (the reference's operations); false if its norm is not
/// finite.
#[inline(always)]
fn pixel(map: &DescMap, q: &[f32], nb: usize, p: usize, out: &mut [f32]) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let mut acc = [0.0f32; BLOCK];
    let mut nrm = 0.0f32;
    for ch in 0..c {
        let t = data[ch * hw + p];
        nrm = t.mul_add(t, nrm);
        for (b, a) in acc[..nb].iter_mut().enumerate() {
            *a = q[b * c + ch].mul_add(t, *a);
        }
    }
    let inv = if nrm > 0.0 { 1.0 / nrm.sqrt() } else { 0.0 };
    for (b, a) in acc[..nb].iter().enumerate() {
        out[b * hw + p] = a * inv;
    }
    nrm <= f32::MAX
}

/// Register-blocked body: `V` pixels at a time with all `NB` queries' accumulators (and the
/// pixel norms) held across the channel loop, so each map value is loaded once per block
/// and no accumulator goes through memory (a pixel-tiled loop stores one per multiply-add).
/// The per-pixel operations are the reference's, in its order; pixels past the last whole
/// `V` run through the reference.
#[inline(always)]
fn blocked<const NB: usize, const V: usize>(map: &DescMap, q: &[f32], out: &mut [f32]) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let mut finite = true;
    let full = hw / V * V;
    let mut p = 0;
    while p < full {
        let mut nrm = [0.0f32; V];
        let mut acc = [[0.0f32; V]; NB];
        for ch in 0..c {
            let t: &[f32; V] = data[ch * hw + p..ch * hw + p + V].try_into().unwrap();
            for (n, &v) in nrm.iter_mut().zip(t) {
                *n = v.mul_add(v, *n);
            }
            for (b, a) in acc.iter_mut().enumerate() {
                let qb = q[b * c + ch];
                for (a, &v) in a.iter_mut().zip(t) {
                    *a = qb.mul_add(v, *a);
                }
            }
        }
        let mut inv = [0.0f32; V];
        for (i, &n) in inv.iter_mut().zip(&nrm) {
            finite &= n <= f32::MAX;
            *i = if n > 0.0 { 1.0 / n.sqrt() } else { 0.0 };
        }
        for (b, a) in acc.iter().enumerate() {
            let o = &mut out[b * hw + p..b * hw + p + V];
            for ((o, &a), &i) in o.iter_mut().zip(a).zip(&inv) {
                *o = a * i;
            }
        }
        p += V;
    }
    for p in full..hw {
        finite &= pixel(map, q, NB, p, out);
    }
    finite
}

/// [`blocked`] for a run-time block size (one instance per size, so the accumulators are
/// registers).
#[inline(always)]
fn blocked_nb<const V: usize>(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    match nb {
        1 => blocked::<1, V>(map, q, out),
        2 => blocked::<2, V>(map, q, out),
        3 => blocked::<3, V>(map, q, out),
        4 => blocked::<4, V>(map, q, out),
        5 => blocked::<5, V>(map, q, out),
        6 => blocked::<6, V>(map, q, out),
        7 => blocked::<7, V>(map, q, out),
        _ => blocked::<BLOCK, V>(map, q, out),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn blocked_avx2(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    blocked_nb::<8>(map, q, nb, out)
}

/// AVX-512: [`blocked`]'s operations written out in intrinsics, 16 pixels per `zmm` by the
/// block's queries. (The generic body at `V = 16` is not vectorised by LLVM under
/// `avx512f`: it came out as scalar FMAs with lane inserts and stack spills, 140 ms a pair on
/// a Sapphire Rapids core against 26 ms for the AVX2 body on Zen 2.) `vfmadd` is `mul_add`,
/// `vsqrtps` and `vdivps` are correctly rounded like `sqrt` and `/`, so the bits are the
/// reference's (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn blocked_avx512(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    // SAFETY (each arm): this function's own contract (AVX-512F present).
    unsafe {
        match nb {
            1 => blocked512::<1>(map, q, out),
            2 => blocked512::<2>(map, q, out),
            3 => blocked512::<3>(map, q, out),
            4 => blocked512::<4>(map, q, out),
            5 => blocked512::<5>(map, q, out),
            6 => blocked512::<6>(map, q, out),
            7 => blocked512::<7>(map, q, out),
            _ => blocked512::<BLOCK>(map, q, out),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn blocked512<const NB: usize>(map: &DescMap, q: &[f32], out: &mut [f32]) -> bool {
    use std::arch::x86_64::*;
    const V: usize = 16;
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    assert!(q.len() >= NB * c && out.len() >= NB * hw && data.len() >= c * hw);
    let mut finite = true;
    let full = hw / V * V;
    let (zero, one, max) = (
        _mm512_setzero_ps(),
        _mm512_set1_ps(1.0),
        _mm512_set1_ps(f32::MAX),
    );
    let mut p = 0;
    while p < full {
        let mut nrm = zero;
        let mut acc = [zero; NB];
        for ch in 0..c {
            // SAFETY: ch * hw + p + V <= c * hw (p + V <= full <= hw), checked above.
            let t = unsafe { _mm512_loadu_ps(data.as_ptr().add(ch * hw + p)) };
            nrm = _mm512_fmadd_ps(t, t, nrm);
            for (b, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(_mm512_set1_ps(q[b * c + ch]), t, *a);
            }
        }
        finite &= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(nrm, max) == 0xffff;
        let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(nrm, zero);
        let inv = _mm512_maskz_div_ps(pos, one, _mm512_sqrt_ps(nrm));
        for (b, &a) in acc.iter().enumerate() {
            // SAFETY: b * hw + p + V <= NB * hw, checked above.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr().add(b * hw + p), _mm512_mul_ps(a, inv)) };
        }
        p += V;
    }
    for p in full..hw {
        finite &= pixel(map, q, NB, p, out);
    }
    finite
}

/// Each column's largest score over rows `rows` of a `w`-wide score map, into `cols` (`w`
/// values; NaN ignored, `-inf` where a column has none): the peak search's first pass. Plain
/// element-wise code compiled once per ISA so it runs 16 (AVX-512) or 8 (AVX2) columns an
/// instruction instead of the baseline's 4; `if v > c { v } else { c }` is `maxps`'s own
/// rule, so every width gives the same bits (tested).
pub fn column_maxima(
    isa: Isa,
    scores: &[f32],
    w: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    assert!(cols.len() == w && rows.end * w <= scores.len());
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            debug_assert!(is_x86_feature_detected!("avx512f"));
            // SAFETY: `Isa::Avx512` is only detected (or chosen by a test from
            // `Isa::supported`) where the CPU reports AVX-512F.
            unsafe { column_maxima_avx512(scores, w, rows, cols) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            debug_assert!(is_x86_feature_detected!("avx2"));
            // SAFETY: `Isa::Avx2Fma` is only detected where the CPU reports AVX2 and FMA.
            unsafe { column_maxima_avx2(scores, w, rows, cols) }
        }
        _ => column_maxima_body(scores, w, rows, cols),
    }
}

#[inline(always)]
fn column_maxima_body(scores: &[f32], w: usize, rows: std::ops::Range<usize>, cols: &mut [f32]) {
    cols.fill(f32::NEG_INFINITY);
    for y in rows {
        for (c, &v) in cols.iter_mut().zip(&scores[y * w..(y + 1) * w]) {
            *c = if v > *c { v } else { *c };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn column_maxima_avx512(
    scores: &[f32],
    w: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    column_maxima_body(scores, w, rows, cols)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn column_maxima_avx2(
    scores: &[f32],
    w: usize,
    rows: std::ops::Range<usize>,
    cols: &mut [f32],
) {
    column_maxima_body(scores, w, rows, cols)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn every_isa_gives_the_reference_bits() {
        for &(c, h, w) in &[(24usize, 7usize, 19usize), (5, 16, 16), (3, 1, 300)] {
            let mut data = noise(c * h * w, (c * h * w) as u64);
            // A zero pixel (norm 0: score 0).
            for ch in 0..c {
                data[ch * h * w + 3] = 0.0;
            }
            let map = DescMap::new(&data, c, h, w).unwrap();
            for nb in 1..=BLOCK {
                let mut q = noise(nb * c, 99 + nb as u64);
                for row in q.chunks_mut(c) {
                    let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
                    row.iter_mut().for_each(|v| *v /= n);
                }
                let mut want = vec![f32::NAN; nb * h * w];
                assert!(reference(&map, &q, nb, &mut want));
                for &isa in &Isa::supported() {
                    let mut got = vec![f32::NAN; nb * h * w];
                    assert!(maps(isa, &map, &q, nb, &mut got));
                    assert_eq!(bits(&got), bits(&want), "{} c {c} nb {nb}", isa.name());
                }
                type Body = fn(&DescMap, &[f32], usize, &mut [f32]) -> bool;
                let bodies: [(usize, Body); 2] = [(8, blocked_nb::<8>), (16, blocked_nb::<16>)];
                for (v, got) in bodies {
                    let mut b = vec![f32::NAN; nb * h * w];
                    assert!(got(&map, &q, nb, &mut b));
                    assert_eq!(bits(&b), bits(&want), "blocked by {v}, nb {nb}");
                }
                assert_eq!(want[3], 0.0);
            }
        }
    }

    #[test]
    fn column_maxima_are_the_scalar_bits_on_every_isa() {
        let (w, h) = (37usize, 11usize);
        let mut scores = noise(w * h, 5);
        // NaN, infinities, signed zeros and a column of NaN only.
        scores[3] = f32::NAN;
        scores[w + 4] = f32::INFINITY;
        scores[2 * w + 5] = f32::NEG_INFINITY;
        scores[6] = 0.0;
        scores[w + 6] = -0.0;
        for y in 0..h {
            scores[y * w + 9] = f32::NAN;
        }
        for rows in [0..h, 2..7, 4..5, 3..3] {
            let mut want = vec![0.0f32; w];
            column_maxima_body(&scores, w, rows.clone(), &mut want);
            for &isa in &Isa::supported() {
                let mut got = vec![1.0f32; w];
                column_maxima(isa, &scores, w, rows.clone(), &mut got);
                assert_eq!(bits(&got), bits(&want), "{} rows {rows:?}", isa.name());
            }
            if !rows.is_empty() {
                assert_eq!(
                    want[9],
                    f32::NEG_INFINITY,
                    "a NaN-only column has no maximum"
                );
            }
        }
    }

    #[test]
    fn non_finite_maps_are_reported() {
        let mut data = noise(4 * 5 * 5, 1);
        data[7] = f32::INFINITY;
        let map = DescMap::new(&data, 4, 5, 5).unwrap();
        let q = [0.5f32; 4];
        for &isa in &Isa::supported() {
            let mut out = vec![0.0; 25];
            assert!(!maps(isa, &map, &q, 1, &mut out), "{}", isa.name());
        }
    }
}
