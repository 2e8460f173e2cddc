//! Whole cosine maps for a block of queries, for decoders that need more than the top-k
//! (the tracker's peak search). The same arithmetic as the top-k kernels, pixel for pixel
//! (per pixel: fused multiply-adds over channels 0..C for the squared norm and each query's
//! dot product, then the product with `1 / sqrt(norm)`), so a map's argmax is the top-1 of
//! [`Matcher::top_k`](super::Matcher::top_k), bit for bit.
//!
//! One generic body, tiled over pixels so a tile's accumulators stay in L1 and the compiler
//! vectorises across pixels; compiled once per ISA (`target_feature`), with the per-pixel
//! scalar reference beside it. Every variant gives the scalar reference's bits (tested).

use super::{DescMap, Isa, BLOCK};

/// Pixels per tile.
const TILE: usize = 128;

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
            unsafe { tiled_avx2(map, q, nb, out) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            debug_assert!(is_x86_feature_detected!("avx512f"));
            // SAFETY: `Matcher::with_isa` only accepts `Isa::Avx512` when the CPU reports
            // AVX-512F.
            unsafe { tiled_avx512(map, q, nb, out) }
        }
        // aarch64 has fused multiply-add in its base ISA: the plain build vectorises.
        #[allow(unreachable_patterns)]
        _ => tiled(map, q, nb, out),
    }
}

/// The reference: one pixel at a time, exactly the top-k scalar kernel's operations.
fn reference(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let mut finite = true;
    for p in 0..hw {
        let mut acc = [0.0f32; BLOCK];
        let mut nrm = 0.0f32;
        for ch in 0..c {
            let t = data[ch * hw + p];
            nrm = t.mul_add(t, nrm);
            for (b, a) in acc[..nb].iter_mut().enumerate() {
                *a = q[b * c + ch].mul_add(t, *a);
            }
        }
        finite &= nrm <= f32::MAX;
        let inv = if nrm > 0.0 { 1.0 / nrm.sqrt() } else { 0.0 };
        for (b, a) in acc[..nb].iter().enumerate() {
            out[b * hw + p] = a * inv;
        }
    }
    finite
}

/// The tiled body every vector variant compiles (inlined into each `target_feature` wrapper).
#[inline(always)]
fn tiled(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    let (c, hw, data) = (map.channels(), map.pixels(), map.data());
    let mut finite = true;
    let mut p0 = 0;
    while p0 < hw {
        let len = TILE.min(hw - p0);
        let mut nrm = [0.0f32; TILE];
        let mut acc = [[0.0f32; TILE]; BLOCK];
        for ch in 0..c {
            let t = &data[ch * hw + p0..ch * hw + p0 + len];
            for (n, &v) in nrm[..len].iter_mut().zip(t) {
                *n = v.mul_add(v, *n);
            }
            for (b, a) in acc[..nb].iter_mut().enumerate() {
                let qb = q[b * c + ch];
                for (a, &v) in a[..len].iter_mut().zip(t) {
                    *a = qb.mul_add(v, *a);
                }
            }
        }
        let mut inv = [0.0f32; TILE];
        for (i, &n) in inv[..len].iter_mut().zip(&nrm[..len]) {
            finite &= n <= f32::MAX;
            *i = if n > 0.0 { 1.0 / n.sqrt() } else { 0.0 };
        }
        for (b, a) in acc[..nb].iter().enumerate() {
            let o = &mut out[b * hw + p0..b * hw + p0 + len];
            for ((o, &a), &i) in o.iter_mut().zip(&a[..len]).zip(&inv[..len]) {
                *o = a * i;
            }
        }
        p0 += len;
    }
    finite
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tiled_avx2(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    tiled(map, q, nb, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn tiled_avx512(map: &DescMap, q: &[f32], nb: usize, out: &mut [f32]) -> bool {
    tiled(map, q, nb, out)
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
                let mut plain = vec![f32::NAN; nb * h * w];
                tiled(&map, &q, nb, &mut plain);
                assert_eq!(bits(&plain), bits(&want));
                assert_eq!(want[3], 0.0);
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
