//! Whole cosine maps for a block of queries, for decoders that need more than the top-k
//! (the tracker's peak search). The same arithmetic as the top-k kernels, pixel for pixel
//! (per pixel: fused multiply-adds over channels 0..C for the squared norm and each query's
//! dot product, then the product with `1 / sqrt(norm)`), so a map's argmax is the top-1 of
//! [`Matcher::top_k`](super::Matcher::top_k), bit for bit.
//!
//! One generic body, register-blocked over `V` pixels by the block's queries (8 pixels for
//! NEON) so the compiler vectorises across pixels and keeps every accumulator in a register;
//! AVX2 and AVX-512 have the same operations in intrinsics (8 pixels a `ymm`, 16 a `zmm`:
//! LLVM's code for the generic body was slow at both widths).
//! The per-pixel scalar reference is beside them; every variant gives its bits (tested).
//!
//! While the scores are in registers each kernel also takes every column's maximum over each
//! band of [`MAP_BAND`] rows (the peak search's first pass, [`column_maxima`]'s output), so
//! the search does not read the whole map back once more (on a Zen 3 core that pass took
//! 40 % of the maps' own time, reading 1.5 MB per block of 8 queries from beyond L2).

use super::{DescMap, Isa, BLOCK};

/// Rows per band of the column maxima [`maps`] writes beside the scores.
pub const MAP_BAND: usize = 8;

/// Scores every pixel of `map` for the `nb` (<= [`BLOCK`]) normalised queries in `q`
/// (`[nb, C]`) into `out` (`[nb, H*W]`), and each query's column maxima per band of
/// [`MAP_BAND`] rows into `cols` (`[nb, ceil(H / MAP_BAND), W]`, as [`column_maxima`] gives
/// them: NaN ignored, `-inf` where a column has none). Returns false if the map has a
/// non-finite value.
pub(super) fn maps(
    isa: Isa,
    map: &DescMap,
    q: &[f32],
    nb: usize,
    out: &mut [f32],
    cols: &mut [f32],
) -> bool {
    debug_assert!((1..=BLOCK).contains(&nb));
    debug_assert_eq!(q.len(), nb * map.channels());
    debug_assert_eq!(out.len(), nb * map.pixels());
    assert_eq!(cols.len(), nb * bands(map) * map.width());
    cols.fill(f32::NEG_INFINITY);
    let mut cm = Cols::new(map, cols);
    let cm = &mut cm;
    match isa {
        Isa::Scalar => reference(map, q, nb, out, cm),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            debug_assert!(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"));
            // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx2Fma` when the CPU reports
            // AVX2 and FMA.
            unsafe { blocked_avx2(map, q, nb, out, cm) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            debug_assert!(is_x86_feature_detected!("avx512f"));
            // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx512` when the CPU reports
            // AVX-512F.
            unsafe { blocked_avx512(map, q, nb, out, cm) }
        }
        // aarch64 has fused multiply-add in its base ISA: the plain build vectorises (NEON's
        // 32 registers hold 8 queries x 8 pixels of accumulators).
        #[allow(unreachable_patterns)]
        _ => blocked_nb::<8>(map, q, nb, out, cm),
    }
}

/// Bands of [`MAP_BAND`] rows in `map`.
pub(super) fn bands(map: &DescMap) -> usize {
    map.height().div_ceil(MAP_BAND)
}

/// The column maxima being gathered: `[nb, bands, W]`.
struct Cols<'a> {
    cols: &'a mut [f32],
    w: usize,
    /// Values per query (`bands * W`).
    per_query: usize,
}

impl<'a> Cols<'a> {
    fn new(map: &DescMap, cols: &'a mut [f32]) -> Self {
        let w = map.width();
        Cols {
            cols,
            w,
            per_query: bands(map) * w,
        }
    }

    /// Where query `b`'s maximum of pixel `p`'s column in `p`'s band lies.
    #[inline(always)]
    fn at(&self, b: usize, p: usize) -> usize {
        let (y, x) = (p / self.w, p % self.w);
        b * self.per_query + y / MAP_BAND * self.w + x
    }

    /// Takes score `v` of query `b` at pixel `p` into its column's maximum (`maxps`'s rule:
    /// NaN never replaces a value).
    #[inline(always)]
    fn take(&mut self, b: usize, p: usize, v: f32) {
        let i = self.at(b, p);
        let c = &mut self.cols[i];
        *c = if v > *c { v } else { *c };
    }
}

/// The reference: one pixel at a time, exactly the top-k scalar kernel's operations.
fn reference(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32], cols: &mut Cols) -> bool {
    (0..map.pixels()).fold(true, |finite, p| pixel(map, q, nb, p, out, cols) & finite)
}

/// Pixel `p` of every query's map (the reference's operations) and its column maxima; false
/// if its norm is not finite.
#[inline(always)]
fn pixel(map: &DescMap, q: &[f32], nb: usize, p: usize, out: &mut [f32], cols: &mut Cols) -> bool {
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
        let s = a * inv;
        out[b * hw + p] = s;
        cols.take(b, p, s);
    }
    nrm <= f32::MAX
}

/// Register-blocked body: `V` pixels at a time with all `NB` queries' accumulators (and the
/// pixel norms) held across the channel loop, so each map value is loaded once per block
/// and no accumulator goes through memory (a pixel-tiled loop stores one per multiply-add).
/// The per-pixel operations are the reference's, in its order; pixels past the last whole
/// `V` run through the reference.
#[inline(always)]
fn blocked<const NB: usize, const V: usize>(
    map: &DescMap,
    q: &[f32],
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let w = map.width();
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
        // Whether the V pixels lie in one row, and where query 0's column maxima for them start.
        let (one_row, at0) = (p % w + V <= w, cols.at(0, p));
        for (b, a) in acc.iter().enumerate() {
            let o = &mut out[b * hw + p..b * hw + p + V];
            for ((o, &a), &i) in o.iter_mut().zip(a).zip(&inv) {
                *o = a * i;
            }
            if one_row {
                let at = at0 + b * cols.per_query;
                for (m, &v) in cols.cols[at..at + V].iter_mut().zip(o.iter()) {
                    *m = if v > *m { v } else { *m };
                }
            } else {
                for (l, &v) in o.iter().enumerate() {
                    cols.take(b, p + l, v);
                }
            }
        }
        p += V;
    }
    for p in full..hw {
        finite &= pixel(map, q, NB, p, out, cols);
    }
    finite
}

/// [`blocked`] for a run-time block size (one instance per size, so the accumulators are
/// registers).
#[inline(always)]
fn blocked_nb<const V: usize>(
    map: &DescMap,
    q: &[f32],
    nb: usize,
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    match nb {
        1 => blocked::<1, V>(map, q, out, cols),
        2 => blocked::<2, V>(map, q, out, cols),
        3 => blocked::<3, V>(map, q, out, cols),
        4 => blocked::<4, V>(map, q, out, cols),
        5 => blocked::<5, V>(map, q, out, cols),
        6 => blocked::<6, V>(map, q, out, cols),
        7 => blocked::<7, V>(map, q, out, cols),
        _ => blocked::<BLOCK, V>(map, q, out, cols),
    }
}

/// AVX2: [`blocked`]'s operations written out in intrinsics, 8 pixels per `ymm` by the
/// block's queries. (LLVM's code for the generic body at `V = 8` kept a bounds check per query
/// and channel, rotated the accumulators through extra registers and spilled one: on a Zen 3
/// core the score maps took 1.75x the fused top-k kernel's time for the same multiply-adds.)
/// `vfmadd` is `mul_add`, `vsqrtps` and `vdivps` are correctly rounded like `sqrt` and `/`, so
/// the bits are the reference's (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn blocked_avx2(
    map: &DescMap,
    q: &[f32],
    nb: usize,
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    // SAFETY (each arm): this function's own contract (AVX2 and FMA present).
    unsafe {
        match nb {
            1 => blocked256::<1>(map, q, out, cols),
            2 => blocked256::<2>(map, q, out, cols),
            3 => blocked256::<3>(map, q, out, cols),
            4 => blocked256::<4>(map, q, out, cols),
            5 => blocked256::<5>(map, q, out, cols),
            6 => blocked256::<6>(map, q, out, cols),
            7 => blocked256::<7>(map, q, out, cols),
            _ => blocked256::<BLOCK>(map, q, out, cols),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn blocked256<const NB: usize>(
    map: &DescMap,
    q: &[f32],
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    use std::arch::x86_64::*;
    const V: usize = 8;
    let (c, hw, data, w) = (map.channels(), map.pixels(), map.data(), map.width());
    assert!(q.len() >= NB * c && out.len() >= NB * hw && data.len() >= c * hw);
    assert!(cols.cols.len() >= NB * cols.per_query && cols.w == w);
    let mut finite = true;
    let full = hw / V * V;
    let (zero, one, max) = (
        _mm256_setzero_ps(),
        _mm256_set1_ps(1.0),
        _mm256_set1_ps(f32::MAX),
    );
    let (dp, qp, op) = (data.as_ptr(), q.as_ptr(), out.as_mut_ptr());
    let mut p = 0;
    while p < full {
        let mut nrm = zero;
        let mut acc = [zero; NB];
        for ch in 0..c {
            // SAFETY: ch * hw + p + V <= c * hw (p + V <= full <= hw), checked above.
            let t = unsafe { _mm256_loadu_ps(dp.add(ch * hw + p)) };
            nrm = _mm256_fmadd_ps(t, t, nrm);
            for (b, a) in acc.iter_mut().enumerate() {
                // SAFETY: b * c + ch < NB * c <= q.len(), checked above.
                let qv = unsafe { _mm256_broadcast_ss(&*qp.add(b * c + ch)) };
                *a = _mm256_fmadd_ps(qv, t, *a);
            }
        }
        finite &= _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(nrm, max)) == 0xff;
        let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(nrm, zero);
        let inv = _mm256_and_ps(_mm256_div_ps(one, _mm256_sqrt_ps(nrm)), pos);
        // Whether the V pixels lie in one row, and where query 0's column maxima for them start.
        let (one_row, at0) = (p % w + V <= w, cols.at(0, p));
        for (b, &a) in acc.iter().enumerate() {
            let s = _mm256_mul_ps(a, inv);
            // SAFETY: b * hw + p + V <= NB * hw <= out.len(), checked above.
            unsafe { _mm256_storeu_ps(op.add(b * hw + p), s) };
            if one_row {
                // The 8 pixels lie in one row: their columns' maxima are 8 consecutive values
                // (`maxps(s, m)` is `if s > m { s } else { m }` lane by lane).
                let at = at0 + b * cols.per_query;
                let m = &mut cols.cols[at..at + V];
                // SAFETY: `m` holds V floats.
                unsafe {
                    let mp = m.as_mut_ptr();
                    _mm256_storeu_ps(mp, _mm256_max_ps(s, _mm256_loadu_ps(mp)));
                }
            } else {
                for l in 0..V {
                    // SAFETY: as the store above.
                    cols.take(b, p + l, unsafe { *op.add(b * hw + p + l) });
                }
            }
        }
        p += V;
    }
    for p in full..hw {
        finite &= pixel(map, q, NB, p, out, cols);
    }
    finite
}

/// AVX-512: [`blocked`]'s operations written out in intrinsics, 16 pixels per `zmm` by the
/// block's queries. (The generic body at `V = 16` is not vectorised by LLVM under
/// `avx512f`: it came out as scalar FMAs with lane inserts and stack spills, 140 ms a pair on
/// a Sapphire Rapids core against 26 ms for the AVX2 body on Zen 2.) `vfmadd` is `mul_add`,
/// `vsqrtps` and `vdivps` are correctly rounded like `sqrt` and `/`, so the bits are the
/// reference's (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn blocked_avx512(
    map: &DescMap,
    q: &[f32],
    nb: usize,
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    // SAFETY (each arm): this function's own contract (AVX-512F present).
    unsafe {
        match nb {
            1 => blocked512::<1>(map, q, out, cols),
            2 => blocked512::<2>(map, q, out, cols),
            3 => blocked512::<3>(map, q, out, cols),
            4 => blocked512::<4>(map, q, out, cols),
            5 => blocked512::<5>(map, q, out, cols),
            6 => blocked512::<6>(map, q, out, cols),
            7 => blocked512::<7>(map, q, out, cols),
            _ => blocked512::<BLOCK>(map, q, out, cols),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn blocked512<const NB: usize>(
    map: &DescMap,
    q: &[f32],
    out: &mut [f32],
    cols: &mut Cols,
) -> bool {
    use std::arch::x86_64::*;
    const V: usize = 16;
    let (c, hw, data, w) = (map.channels(), map.pixels(), map.data(), map.width());
    assert!(q.len() >= NB * c && out.len() >= NB * hw && data.len() >= c * hw);
    assert!(cols.cols.len() >= NB * cols.per_query && cols.w == w);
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
        // Whether the V pixels lie in one row, and where query 0's column maxima for them start.
        let (one_row, at0) = (p % w + V <= w, cols.at(0, p));
        for (b, &a) in acc.iter().enumerate() {
            let s = _mm512_mul_ps(a, inv);
            let op = out.as_mut_ptr();
            // SAFETY: b * hw + p + V <= NB * hw, checked above.
            unsafe { _mm512_storeu_ps(op.add(b * hw + p), s) };
            if one_row {
                // As the AVX2 body: 16 consecutive column maxima, `maxps(s, m)` lane by lane.
                let at = at0 + b * cols.per_query;
                let m = &mut cols.cols[at..at + V];
                // SAFETY: `m` holds V floats.
                unsafe {
                    let mp = m.as_mut_ptr();
                    _mm512_storeu_ps(mp, _mm512_max_ps(s, _mm512_loadu_ps(mp)));
                }
            } else {
                for l in 0..V {
                    cols.take(b, p + l, out[b * hw + p + l]);
                }
            }
        }
        p += V;
    }
    for p in full..hw {
        finite &= pixel(map, q, NB, p, out, cols);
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

    /// The column maxima of each query's map, per band, as the peak search's own first pass
    /// computes them from the map.
    fn columns_of(maps: &[f32], nb: usize, h: usize, w: usize) -> Vec<f32> {
        let bands = h.div_ceil(MAP_BAND);
        let mut want = vec![0.0f32; nb * bands * w];
        for b in 0..nb {
            for band in 0..bands {
                let rows = band * MAP_BAND..((band + 1) * MAP_BAND).min(h);
                let o = (b * bands + band) * w;
                column_maxima_body(
                    &maps[b * h * w..(b + 1) * h * w],
                    w,
                    rows,
                    &mut want[o..o + w],
                );
            }
        }
        want
    }

    #[test]
    fn every_isa_gives_the_reference_bits() {
        // Widths that are and are not multiples of 8 and 16 (runs of pixels across rows), a
        // last band shorter than the others, one row.
        for &(c, h, w) in &[
            (24usize, 7usize, 19usize),
            (5, 16, 16),
            (3, 1, 300),
            (24, 19, 32),
            (4, 9, 24),
        ] {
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
                let ncols = nb * h.div_ceil(MAP_BAND) * w;
                let mut want = vec![f32::NAN; nb * h * w];
                let mut want_cols = vec![f32::NEG_INFINITY; ncols];
                assert!(reference(
                    &map,
                    &q,
                    nb,
                    &mut want,
                    &mut Cols::new(&map, &mut want_cols)
                ));
                // The reference's column maxima are the first pass's over its maps.
                assert_eq!(bits(&want_cols), bits(&columns_of(&want, nb, h, w)));
                for &isa in &Isa::supported() {
                    let mut got = vec![f32::NAN; nb * h * w];
                    let mut cols = vec![7.0f32; ncols];
                    assert!(maps(isa, &map, &q, nb, &mut got, &mut cols));
                    assert_eq!(bits(&got), bits(&want), "{} c {c} nb {nb}", isa.name());
                    assert_eq!(
                        bits(&cols),
                        bits(&want_cols),
                        "{} {w}x{h} nb {nb}",
                        isa.name()
                    );
                }
                type Body = fn(&DescMap, &[f32], usize, &mut [f32], &mut Cols) -> bool;
                let bodies: [(usize, Body); 2] = [(8, blocked_nb::<8>), (16, blocked_nb::<16>)];
                for (v, got) in bodies {
                    let mut b = vec![f32::NAN; nb * h * w];
                    let mut cols = vec![f32::NEG_INFINITY; ncols];
                    assert!(got(&map, &q, nb, &mut b, &mut Cols::new(&map, &mut cols)));
                    assert_eq!(bits(&b), bits(&want), "blocked by {v}, nb {nb}");
                    assert_eq!(bits(&cols), bits(&want_cols), "blocked by {v}, {w}x{h}");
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
            let mut cols = vec![0.0; 5];
            assert!(
                !maps(isa, &map, &q, 1, &mut out, &mut cols),
                "{}",
                isa.name()
            );
        }
    }
}
