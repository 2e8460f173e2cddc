//! The matcher: bilinear sampling of query descriptors and a fused cosine top-k over every
//! pixel of a target descriptor map.
//!
//! The target map is planar (`[C, H, W]`, channel-major, as the network's pixel-shuffled heads
//! produce it). Matching is fused: no `H x W` similarity map is materialised. Queries are taken
//! in blocks of up to [`BLOCK`], so the map streams from memory once per block; within a block
//! every pixel's squared norm is computed once and shared by the block's queries. The score of
//! pixel `p` for query `q` is the cosine `<q, t_p> / (|q| |t_p|)`.
//!
//! Kernels: AVX-512, AVX2+FMA and a scalar reference, picked once at run time by CPU features
//! ([`Isa::detect`]); `POINTST3R_FORCE_SCALAR=1` forces the scalar path. All kernels run the
//! same floating-point operations in the same order (fused multiply-adds over channels 0..C,
//! then one division by the square root of the norm), so they return identical indices and
//! scores, ties broken towards the lower pixel index.
//!
//! Pixel convention for sampling (the reference tracker's): pixel (row i, column j) of the map
//! has its centre at (x, y) = (j, i); coordinates outside the map are clamped to its border.

mod kernels;
mod maps;

pub use maps::{column_maxima, MAP_BAND};

use crate::error::{Error, Result};

/// Queries per block: the map streams from memory once per block.
pub const BLOCK: usize = 8;

/// The instruction sets the matcher has kernels for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Scalar,
    Avx2Fma,
    Avx512,
    /// aarch64 Advanced SIMD.
    Neon,
}

impl Isa {
    /// The best instruction set this CPU supports, unless `POINTST3R_FORCE_SCALAR` is set to a
    /// value other than `0`. Detected once and cached.
    pub fn detect() -> Isa {
        static BEST: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| {
            let forced =
                std::env::var("POINTST3R_FORCE_SCALAR").is_ok_and(|v| !v.is_empty() && v != "0");
            if forced {
                return Isa::Scalar;
            }
            Self::supported().into_iter().last().unwrap_or(Isa::Scalar)
        })
    }

    /// Every instruction set this CPU can run, scalar first.
    pub fn supported() -> Vec<Isa> {
        let mut v = vec![Isa::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                v.push(Isa::Avx2Fma);
            }
            if is_x86_feature_detected!("avx512f") {
                v.push(Isa::Avx512);
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            if std::arch::is_aarch64_feature_detected!("neon") {
                v.push(Isa::Neon);
            }
        }
        v
    }

    /// A short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Avx512 => "avx512f",
            Isa::Neon => "neon",
        }
    }
}

/// A planar descriptor map `[C, H, W]` borrowed from the network's output.
#[derive(Clone, Copy, Debug)]
pub struct DescMap<'a> {
    data: &'a [f32],
    channels: usize,
    height: usize,
    width: usize,
}

impl<'a> DescMap<'a> {
    /// Wraps `data` (length `channels * height * width`, channel-major).
    pub fn new(data: &'a [f32], channels: usize, height: usize, width: usize) -> Result<Self> {
        if channels == 0 || height == 0 || width == 0 {
            return Err(Error::Invalid(format!(
                "descriptor map [{channels}, {height}, {width}] is empty"
            )));
        }
        let need = channels
            .checked_mul(height)
            .and_then(|v| v.checked_mul(width))
            .ok_or_else(|| Error::Invalid("descriptor map size overflows".into()))?;
        if data.len() != need {
            return Err(Error::Invalid(format!(
                "descriptor map [{channels}, {height}, {width}] needs {need} values, got {}",
                data.len()
            )));
        }
        Ok(DescMap {
            data,
            channels,
            height,
            width,
        })
    }

    pub fn channels(&self) -> usize {
        self.channels
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn width(&self) -> usize {
        self.width
    }
    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.height * self.width
    }
    /// The raw planar data.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }

    /// Bilinear sample at (x, y) (pixel centres at integer coordinates, border clamped) into
    /// `out` (length `channels`). Non-finite coordinates are an error.
    pub fn sample(&self, x: f32, y: f32, out: &mut [f32]) -> Result<()> {
        if !(x.is_finite() && y.is_finite()) {
            return Err(Error::Invalid(format!(
                "query point ({x}, {y}) is not finite"
            )));
        }
        if out.len() != self.channels {
            return Err(Error::Invalid(format!(
                "sample buffer has {} values, the map has {} channels",
                out.len(),
                self.channels
            )));
        }
        let (w, h) = (self.width, self.height);
        let xc = x.clamp(0.0, (w - 1) as f32);
        let yc = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (xc.floor() as usize, yc.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (xc - x0 as f32, yc - y0 as f32);
        let plane = w * h;
        for (c, o) in out.iter_mut().enumerate() {
            let p = &self.data[c * plane..(c + 1) * plane];
            let top = p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx;
            let bottom = p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx;
            *o = top * (1.0 - fy) + bottom * fy;
        }
        Ok(())
    }
}

/// One match: a pixel index of the target map (`y * W + x`) and its cosine score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub index: u32,
    pub score: f32,
}

impl Match {
    const EMPTY: Match = Match {
        index: u32::MAX,
        score: f32::NEG_INFINITY,
    };

    /// (x, y) of the pixel in a map of width `w`.
    pub fn xy(&self, w: usize) -> (usize, usize) {
        (self.index as usize % w, self.index as usize / w)
    }
}

/// A reusable matcher: all buffers are sized at construction, so [`Matcher::top_k`] allocates
/// nothing.
pub struct Matcher {
    isa: Isa,
    k: usize,
    channels: usize,
    max_queries: usize,
    /// `[max_queries, channels]` query descriptors, divided by their norms.
    queries: Vec<f32>,
    /// `[max_queries, k]` results, best first.
    results: Vec<Match>,
}

impl Matcher {
    /// A matcher for up to `max_queries` queries of `channels`-d descriptors, keeping the best
    /// `k` pixels per query, with the best kernel for this CPU.
    pub fn new(max_queries: usize, channels: usize, k: usize) -> Result<Self> {
        Self::with_isa(max_queries, channels, k, Isa::detect())
    }

    /// As [`Matcher::new`] with a given instruction set (it must be in [`Isa::supported`]).
    pub fn with_isa(max_queries: usize, channels: usize, k: usize, isa: Isa) -> Result<Self> {
        if k == 0 || channels == 0 {
            return Err(Error::Invalid(format!(
                "matcher needs k >= 1 and channels >= 1 (got k = {k}, channels = {channels})"
            )));
        }
        if !Isa::supported().contains(&isa) {
            return Err(Error::Invalid(format!(
                "this CPU cannot run the {} kernel",
                isa.name()
            )));
        }
        Ok(Matcher {
            isa,
            k,
            channels,
            max_queries,
            queries: vec![0.0; max_queries * channels],
            results: vec![Match::EMPTY; max_queries * k],
        })
    }

    /// Queries the matcher has room for.
    pub fn max_queries(&self) -> usize {
        self.max_queries
    }

    /// Makes room for at least `max_queries` queries (allocates only when it grows).
    pub fn reserve(&mut self, max_queries: usize) {
        if max_queries > self.max_queries {
            self.max_queries = max_queries;
            self.queries.resize(max_queries * self.channels, 0.0);
            self.results.resize(max_queries * self.k, Match::EMPTY);
        }
    }

    /// The kernel in use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Results kept per query.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Query descriptor slot `i` (length `channels`), to fill before [`Matcher::top_k`]; e.g.
    /// with [`DescMap::sample`].
    pub fn query_mut(&mut self, i: usize) -> &mut [f32] {
        &mut self.queries[i * self.channels..(i + 1) * self.channels]
    }

    /// Query descriptor `i` as [`Matcher::top_k`] left it (divided by its norm).
    pub fn query(&self, i: usize) -> &[f32] {
        &self.queries[i * self.channels..(i + 1) * self.channels]
    }

    /// Query `i`'s `k` results from the last [`Matcher::top_k`], best first.
    pub fn result(&self, i: usize) -> &[Match] {
        &self.results[i * self.k..(i + 1) * self.k]
    }

    /// Finds, for queries `0..n` (filled with [`Matcher::query_mut`]), the `k` best pixels of
    /// `map` by cosine similarity. Returns `[n, k]` matches, best first per query; when the
    /// map has fewer than `k` pixels the remaining slots hold `index == u32::MAX` and a score
    /// of negative infinity. Non-finite query or map values are an error.
    pub fn top_k(&mut self, map: &DescMap, n: usize) -> Result<&[Match]> {
        if n > self.max_queries {
            return Err(Error::Invalid(format!(
                "{n} queries, the matcher was sized for {}",
                self.max_queries
            )));
        }
        if map.channels() != self.channels {
            return Err(Error::Invalid(format!(
                "descriptor map has {} channels, the matcher {}",
                map.channels(),
                self.channels
            )));
        }
        if map.pixels() >= u32::MAX as usize {
            return Err(Error::Invalid("descriptor map has too many pixels".into()));
        }
        self.normalise(n)?;
        let c = self.channels;
        let k = self.k;
        self.results[..n * k].fill(Match::EMPTY);
        let mut finite = true;
        for b in (0..n).step_by(BLOCK) {
            let nb = BLOCK.min(n - b);
            let q = &self.queries[b * c..(b + nb) * c];
            let r = &mut self.results[b * k..(b + nb) * k];
            finite &= kernels::block(self.isa, map, q, nb, k, r);
        }
        if !finite {
            return Err(Error::Invalid(
                "descriptor map holds non-finite values".into(),
            ));
        }
        Ok(&self.results[..n * k])
    }

    /// Divides query descriptors `0..n` by their norms, as [`Matcher::top_k`] does first (call
    /// it before [`Matcher::score_maps`]). A non-finite query is an error.
    pub fn normalise(&mut self, n: usize) -> Result<()> {
        if n > self.max_queries {
            return Err(Error::Invalid(format!(
                "{n} queries, the matcher was sized for {}",
                self.max_queries
            )));
        }
        let c = self.channels;
        for (i, q) in self.queries[..n * c].chunks_exact_mut(c).enumerate() {
            let mut nrm = 0.0f32;
            for &v in q.iter() {
                nrm = v.mul_add(v, nrm);
            }
            if !nrm.is_finite() {
                return Err(Error::Invalid(format!(
                    "query {i} has a non-finite descriptor"
                )));
            }
            let inv = if nrm > 0.0 { 1.0 / nrm.sqrt() } else { 0.0 };
            for v in q.iter_mut() {
                *v *= inv;
            }
        }
        Ok(())
    }

    /// The whole cosine map of queries `start..start + nb` (at most [`BLOCK`], normalised by
    /// [`Matcher::normalise`]) over every pixel of `map`, into `out` (`[nb, H*W]`): the same
    /// scores as [`Matcher::top_k`], bit for bit, for decoders that need more than the top-k.
    /// Beside them, each map's column maxima per band of [`MAP_BAND`] rows into `cols`
    /// (`[nb, ceil(H / MAP_BAND), W]`; what [`column_maxima`] gives for each band of the map),
    /// the peak search's first pass, taken while the scores are in registers.
    pub fn score_maps(
        &self,
        map: &DescMap,
        start: usize,
        nb: usize,
        out: &mut [f32],
        cols: &mut [f32],
    ) -> Result<()> {
        if nb == 0 || nb > BLOCK || start + nb > self.max_queries {
            return Err(Error::Invalid(format!(
                "score maps for queries {start}..{}: at most {BLOCK} of the {} the matcher holds",
                start + nb,
                self.max_queries
            )));
        }
        if map.channels() != self.channels {
            return Err(Error::Invalid(format!(
                "descriptor map has {} channels, the matcher {}",
                map.channels(),
                self.channels
            )));
        }
        if out.len() != nb * map.pixels() {
            return Err(Error::Invalid(format!(
                "score maps need {} values, the buffer holds {}",
                nb * map.pixels(),
                out.len()
            )));
        }
        let ncols = nb * maps::bands(map) * map.width();
        if cols.len() != ncols {
            return Err(Error::Invalid(format!(
                "column maxima need {ncols} values, the buffer holds {}",
                cols.len()
            )));
        }
        let c = self.channels;
        if !maps::maps(
            self.isa,
            map,
            &self.queries[start * c..(start + nb) * c],
            nb,
            out,
            cols,
        ) {
            return Err(Error::Invalid(
                "descriptor map holds non-finite values".into(),
            ));
        }
        Ok(())
    }
}

/// Inserts (index, score) into `top` (sorted best first) if it beats the last entry. Equal
/// scores keep the earlier (lower) index first.
#[inline]
pub(crate) fn insert(top: &mut [Match], index: u32, score: f32) {
    let k = top.len();
    // NaN never enters: `>` is false for it.
    if score.partial_cmp(&top[k - 1].score) != Some(std::cmp::Ordering::Greater) {
        return;
    }
    let mut pos = k - 1;
    while pos > 0 && score > top[pos - 1].score {
        top[pos] = top[pos - 1];
        pos -= 1;
    }
    top[pos] = Match { index, score };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic generator (tests must not depend on a seed library's versions).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    /// The plain definition: cosine with every pixel, sorted, ties by index.
    fn naive(map: &DescMap, q: &[f32], k: usize) -> Vec<(u32, f32)> {
        assert_eq!(q.len(), map.channels());
        let hw = map.pixels();
        let qn = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        let mut all: Vec<(u32, f32)> = (0..hw)
            .map(|p| {
                let (mut d, mut n) = (0.0f32, 0.0f32);
                for (ch, qc) in q.iter().enumerate() {
                    let t = map.data()[ch * hw + p];
                    d += qc * t;
                    n += t * t;
                }
                (p as u32, d / (qn * n.sqrt()))
            })
            .collect();
        all.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap().then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }

    fn random_map(rng: &mut Lcg, c: usize, h: usize, w: usize) -> Vec<f32> {
        (0..c * h * w).map(|_| rng.next()).collect()
    }

    /// So that the kernel tests below do cover NEON when run on aarch64 (scripts/test-aarch64.sh).
    #[test]
    #[cfg(target_arch = "aarch64")]
    fn neon_is_tested_on_aarch64() {
        assert!(Isa::supported().contains(&Isa::Neon));
    }

    #[test]
    fn every_kernel_equals_scalar_exactly() {
        let mut rng = Lcg(1);
        // Sizes that are not multiples of the vector widths, k > 1, k > pixels, odd blocks.
        for &(c, h, w, n, k) in &[
            (24, 7, 9, 13, 1),
            (24, 16, 16, 8, 3),
            (24, 5, 3, 3, 20),
            (7, 11, 13, 17, 4),
            (1, 1, 1, 2, 2),
            (24, 33, 31, 1, 5),
            (32, 4, 40, 9, 1),
        ] {
            let data = random_map(&mut rng, c, h, w);
            let map = DescMap::new(&data, c, h, w).unwrap();
            let qs: Vec<f32> = (0..n * c).map(|_| rng.next()).collect();
            let mut reference = None;
            for isa in Isa::supported() {
                let mut m = Matcher::with_isa(n, c, k, isa).unwrap();
                for i in 0..n {
                    m.query_mut(i).copy_from_slice(&qs[i * c..(i + 1) * c]);
                }
                let got = m.top_k(&map, n).unwrap().to_vec();
                match &reference {
                    None => reference = Some(got),
                    Some(r) => assert_eq!(
                        &got,
                        r,
                        "{} vs scalar, shape {c}x{h}x{w} n={n} k={k}",
                        isa.name()
                    ),
                }
            }
            // The scalar reference agrees with the plain definition (up to rounding).
            let r = reference.unwrap();
            for i in 0..n {
                let want = naive(&map, &qs[i * c..(i + 1) * c], k);
                for (j, (idx, score)) in want.iter().enumerate() {
                    let got = r[i * k + j];
                    assert!((got.score - score).abs() < 1e-5, "score {got:?} vs {score}");
                    if j == 0 {
                        assert_eq!(got.index, *idx);
                    }
                }
                for j in want.len()..k {
                    assert_eq!(r[i * k + j], Match::EMPTY);
                }
            }
        }
    }

    #[test]
    fn ties_prefer_the_lower_index_in_every_kernel() {
        // Every pixel identical: the best k are pixels 0..k in order.
        let (c, h, w) = (24, 9, 21);
        let data = vec![0.5f32; c * h * w];
        let map = DescMap::new(&data, c, h, w).unwrap();
        for isa in Isa::supported() {
            let mut m = Matcher::with_isa(3, c, 4, isa).unwrap();
            for i in 0..3 {
                m.query_mut(i).fill(1.0);
            }
            let r = m.top_k(&map, 3).unwrap();
            for q in 0..3 {
                let idx: Vec<u32> = r[q * 4..q * 4 + 4].iter().map(|m| m.index).collect();
                assert_eq!(idx, vec![0, 1, 2, 3], "{}", isa.name());
            }
        }
    }

    #[test]
    fn finds_a_planted_match() {
        let mut rng = Lcg(9);
        let (c, h, w) = (24, 20, 30);
        let mut data = random_map(&mut rng, c, h, w);
        let target = 17 * w + 23;
        let q: Vec<f32> = (0..c).map(|_| rng.next()).collect();
        for ch in 0..c {
            data[ch * h * w + target] = q[ch] * 3.0;
        }
        let map = DescMap::new(&data, c, h, w).unwrap();
        for isa in Isa::supported() {
            let mut m = Matcher::with_isa(1, c, 1, isa).unwrap();
            m.query_mut(0).copy_from_slice(&q);
            let r = m.top_k(&map, 1).unwrap()[0];
            assert_eq!(r.xy(w), (23, 17));
            assert!((r.score - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn non_finite_inputs_are_rejected() {
        let (c, h, w) = (4, 3, 3);
        let mut data = vec![1.0f32; c * h * w];
        data[5] = f32::NAN;
        let map = DescMap::new(&data, c, h, w).unwrap();
        for isa in Isa::supported() {
            let mut m = Matcher::with_isa(1, c, 1, isa).unwrap();
            m.query_mut(0).fill(1.0);
            assert!(m
                .top_k(&map, 1)
                .unwrap_err()
                .to_string()
                .contains("non-finite"));
        }
        let good = vec![1.0f32; c * h * w];
        let map = DescMap::new(&good, c, h, w).unwrap();
        let mut m = Matcher::new(1, c, 1).unwrap();
        m.query_mut(0)[2] = f32::INFINITY;
        assert!(m
            .top_k(&map, 1)
            .unwrap_err()
            .to_string()
            .contains("query 0"));
        assert!(m.top_k(&map, 2).is_err());
        assert!(DescMap::new(&good, c, h, w + 1).is_err());
        assert!(Matcher::new(1, c, 0).is_err());
    }

    #[test]
    fn bilinear_sampling_convention() {
        // One channel, 2x3 map: value = 10*row + col. Pixel centres at integer coordinates.
        let data = vec![0.0, 1.0, 2.0, 10.0, 11.0, 12.0];
        let map = DescMap::new(&data, 1, 2, 3).unwrap();
        let mut out = [0.0f32];
        map.sample(1.0, 1.0, &mut out).unwrap();
        assert_eq!(out[0], 11.0);
        map.sample(0.5, 0.5, &mut out).unwrap();
        assert_eq!(out[0], 5.5);
        map.sample(1.25, 0.0, &mut out).unwrap();
        assert_eq!(out[0], 1.25);
        // Clamped at the borders.
        map.sample(-3.0, 7.0, &mut out).unwrap();
        assert_eq!(out[0], 10.0);
        map.sample(2.9, -1.0, &mut out).unwrap();
        assert_eq!(out[0], 2.0);
        assert!(map.sample(f32::NAN, 0.0, &mut out).is_err());
    }
}
