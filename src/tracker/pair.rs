//! The per-pair hot path of the tracker: query groups, descriptor sampling, matching and the
//! rows of the track buffer one pair writes.

use super::decode::{Candidate, PeakSearch};
use crate::error::{Error, Result};
use crate::io::tracks::TrackPoint;
use crate::matcher::{DescMap, Matcher, BLOCK, MAP_BAND};
use crate::runtime::{PairOutputs, PointmapOutputs};

/// Queries sharing a query frame.
pub(super) struct Group {
    pub(super) frame: usize,
    pub(super) rows: Vec<usize>,
    /// Query points as given (raster pixels of the original frame).
    pub(super) orig: Vec<(f32, f32)>,
    /// Query points in network pixels (centres at integers).
    pub(super) net_xy: Vec<(f32, f32)>,
    /// Flat index of each query's pixel (clamped, truncated) in the network's maps.
    pub(super) pixel: Vec<usize>,
}

/// The per-pair hot path: sampling, matching, bookkeeping. Every buffer is sized up front.
pub(super) struct PairMatcher {
    pub(super) matcher: Matcher,
    pub(super) planar2: Vec<f32>,
    pub(super) channels: usize,
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) planar: bool,
    pub(super) refine: bool,
    /// Added to a matched network pixel before scaling back (0.5 for [`PixelConvention::Raster`]).
    pub(super) shift: f64,
    /// Original pixels per network pixel.
    pub(super) scale: (f64, f64),
    /// Candidates kept per query and frame: 1 for the argmax, `k` for the Viterbi decoder
    /// (which then fills them from the peaks of whole cosine maps).
    pub(super) k: usize,
    /// `[BLOCK, H*W]` cosine maps (empty unless `viterbi`).
    pub(super) maps: Vec<f32>,
    /// `[BLOCK, ceil(H / MAP_BAND), W]`: each map's column maxima per band of rows, written
    /// with the maps (the peak search's first pass; empty unless `viterbi`).
    pub(super) cols: Vec<f32>,
    /// One map's peaks (capacity `k`).
    pub(super) peaks: Vec<(u32, f32)>,
    /// The peak search's buffers (sized for the maps when `viterbi`).
    pub(super) search: PeakSearch,
    /// Whether candidates are kept for the Viterbi decoder.
    pub(super) viterbi: bool,
    /// Whether the query's own position is always a candidate ([`ViterbiParams::stay`](super::decode::ViterbiParams::stay)).
    pub(super) stay: bool,
}

/// `[H*W, C]` -> `[C, H*W]`, in blocks of 64 pixels (a block's reads stay in L1 and each
/// channel's writes are contiguous runs).
fn to_planar(hwc: &[f32], c: usize, out: &mut [f32]) {
    const B: usize = 64;
    let hw = hwc.len() / c;
    for p0 in (0..hw).step_by(B) {
        let n = B.min(hw - p0);
        let block = &hwc[p0 * c..(p0 + n) * c];
        for ch in 0..c {
            let dst = &mut out[ch * hw + p0..ch * hw + p0 + n];
            for (p, d) in dst.iter_mut().enumerate() {
                *d = block[p * c + ch];
            }
        }
    }
}

/// Bilinear sample of an `[H, W, C]` map at (x, y), with exactly [`DescMap::sample`]'s
/// arithmetic (so both layouts give the same bits).
fn sample_hwc(
    data: &[f32],
    c: usize,
    h: usize,
    w: usize,
    x: f32,
    y: f32,
    out: &mut [f32],
) -> Result<()> {
    if !(x.is_finite() && y.is_finite()) {
        return Err(Error::Invalid(format!(
            "query point ({x}, {y}) is not finite"
        )));
    }
    if data.len() != h * w * c || out.len() != c {
        return Err(Error::Invalid(format!(
            "descriptor map of {} values is not [{h}, {w}, {c}]",
            data.len()
        )));
    }
    let xc = x.clamp(0.0, (w - 1) as f32);
    let yc = y.clamp(0.0, (h - 1) as f32);
    let (x0, y0) = (xc.floor() as usize, yc.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (xc - x0 as f32, yc - y0 as f32);
    let px = |yy: usize, xx: usize| &data[(yy * w + xx) * c..(yy * w + xx + 1) * c];
    let (p00, p01, p10, p11) = (px(y0, x0), px(y0, x1), px(y1, x0), px(y1, x1));
    for (ch, o) in out.iter_mut().enumerate() {
        let top = p00[ch] * (1.0 - fx) + p01[ch] * fx;
        let bottom = p10[ch] * (1.0 - fx) + p11[ch] * fx;
        *o = top * (1.0 - fy) + bottom * fy;
    }
    Ok(())
}

/// Vertex offset of the parabola through (-1, a), (0, b), (1, c), in [-0.5, 0.5]; 0 when
/// the scores are not a peak.
fn parabola_offset(a: f32, b: f32, c: f32) -> f32 {
    let den = a - 2.0 * b + c;
    if den.is_nan() || den >= 0.0 || !a.is_finite() || !c.is_finite() {
        return 0.0;
    }
    (0.5 * (a - c) / den).clamp(-0.5, 0.5)
}

impl PairMatcher {
    /// Cosine of unit query `q` with pixel `p` of planar map `m`.
    pub(super) fn cosine(&self, m: &[f32], q: &[f32], p: usize) -> f32 {
        let plane = self.width * self.height;
        let (mut dot, mut nrm) = (0.0f32, 0.0f32);
        for (c, &qc) in q.iter().enumerate() {
            let v = m[c * plane + p];
            dot = qc.mul_add(v, dot);
            nrm = v.mul_add(v, nrm);
        }
        if nrm > 0.0 {
            dot / nrm.sqrt()
        } else {
            0.0
        }
    }

    /// Matches `group`'s queries from the pair's view 1 into view 2 and writes frame `t`'s
    /// points into `row` (one entry per query of the tracker). Allocates nothing.
    pub(super) fn run(
        &mut self,
        group: &Group,
        out: &PairOutputs,
        pm: Option<&PointmapOutputs>,
        row: &mut [TrackPoint],
        query_row: &mut [TrackPoint],
        cands: &mut [Candidate],
    ) -> Result<()> {
        let (c, w, h) = (self.channels, self.width, self.height);
        let n = group.rows.len();
        // Query descriptors are sampled straight from view 1's map in either layout; only view
        // 2's map, which the matcher streams, is made planar.
        let d2: &[f32] = if self.planar {
            let map1 = DescMap::new(out.desc1(), c, h, w)?;
            for (k, &(x, y)) in group.net_xy.iter().enumerate() {
                map1.sample(x, y, self.matcher.query_mut(k))?;
            }
            out.desc2()
        } else {
            let d1 = out.desc1();
            for (k, &(x, y)) in group.net_xy.iter().enumerate() {
                sample_hwc(d1, c, h, w, x, y, self.matcher.query_mut(k))?;
            }
            to_planar(out.desc2(), c, &mut self.planar2);
            &self.planar2
        };
        let map2 = DescMap::new(d2, c, h, w)?;
        let vis = out.vis1();
        let (sx, sy) = self.scale;
        if self.viterbi {
            // Candidates for the Viterbi decoder: the k best local maxima of each query's
            // whole cosine map; the provisional point is the best of them (the argmax).
            let (hw, kk) = (w * h, self.k);
            self.matcher.normalise(n)?;
            for b0 in (0..n).step_by(BLOCK) {
                let nb = BLOCK.min(n - b0);
                let maps = &mut self.maps[..nb * hw];
                let per_query = h.div_ceil(MAP_BAND) * w;
                let cols = &mut self.cols[..nb * per_query];
                self.matcher.score_maps(&map2, b0, nb, maps, cols)?;
                for kq in 0..nb {
                    let s = &maps[kq * hw..(kq + 1) * hw];
                    let cq = &cols[kq * per_query..(kq + 1) * per_query];
                    self.search
                        .find_with_columns(s, cq, w, h, kk, &mut self.peaks);
                    let k = b0 + kq;
                    let i = group.rows[k];
                    let cs = &mut cands[i * kk..(i + 1) * kk];
                    for (slot, cand) in cs.iter_mut().enumerate() {
                        let Some(&(p, score)) = self.peaks.get(slot) else {
                            *cand = Candidate::NONE;
                            continue;
                        };
                        let p = p as usize;
                        let (jx, jy) = (p % w, p / w);
                        let (mut fx, mut fy) = (jx as f32, jy as f32);
                        if self.refine {
                            if jx > 0 && jx + 1 < w {
                                fx += parabola_offset(s[p - 1], score, s[p + 1]);
                            }
                            if jy > 0 && jy + 1 < h {
                                fy += parabola_offset(s[p - w], score, s[p + w]);
                            }
                        }
                        let mut xyz = [f32::NAN; 3];
                        if let Some(pm) = pm {
                            xyz.copy_from_slice(&pm.pts3d2()[p * 3..p * 3 + 3]);
                        }
                        *cand = Candidate {
                            x: ((f64::from(fx) + self.shift) * sx) as f32,
                            y: ((f64::from(fy) + self.shift) * sy) as f32,
                            score,
                            xyz,
                        };
                    }
                    let px = group.pixel[k];
                    // The query's own position (as given, so a still point does not move by
                    // a fraction of a pixel either), scored by its pixel's cosine, in the first
                    // free slot, else in place of the weakest peak (slot 0, the best, stays the
                    // argmax; with k 1 there is no room).
                    let slot = self.peaks.len().min(kk - 1);
                    if self.stay && slot > 0 {
                        let mut xyz = [f32::NAN; 3];
                        if let Some(pm) = pm {
                            xyz.copy_from_slice(&pm.pts3d2()[px * 3..px * 3 + 3]);
                        }
                        let (x, y) = group.orig[k];
                        cs[slot] = Candidate {
                            x,
                            y,
                            score: s[px],
                            xyz,
                        };
                    }
                    let best = cs[0];
                    let visible = vis.is_some_and(|v| v[px] > 0.0);
                    if let Some(pm) = pm {
                        // As the argmax path: the latest pair's estimate.
                        query_row[i]
                            .xyz
                            .copy_from_slice(&pm.pts3d1()[px * 3..px * 3 + 3]);
                    }
                    row[i] = TrackPoint {
                        x: best.x,
                        y: best.y,
                        visible: vis.is_none() || visible,
                        score: best.score,
                        xyz: best.xyz,
                    };
                }
            }
            return Ok(());
        }
        self.matcher.top_k(&map2, n)?;
        for k in 0..n {
            let best = self.matcher.result(k)[0];
            let (jx, jy) = best.xy(w);
            let (mut fx, mut fy) = (jx as f32, jy as f32);
            if self.refine {
                let q = self.matcher.query(k);
                let p = best.index as usize;
                if jx > 0 && jx + 1 < w {
                    let a = self.cosine(d2, q, p - 1);
                    let b = self.cosine(d2, q, p + 1);
                    fx += parabola_offset(a, best.score, b);
                }
                if jy > 0 && jy + 1 < h {
                    let a = self.cosine(d2, q, p - w);
                    let b = self.cosine(d2, q, p + w);
                    fy += parabola_offset(a, best.score, b);
                }
            }
            let i = group.rows[k];
            let px = group.pixel[k];
            let visible = vis.is_some_and(|v| v[px] > 0.0);
            let mut xyz = [f32::NAN; 3];
            if let Some(pm) = pm {
                let p = best.index as usize * 3;
                xyz.copy_from_slice(&pm.pts3d2()[p..p + 3]);
                // As the reference tracker: the latest pair's estimate.
                query_row[i]
                    .xyz
                    .copy_from_slice(&pm.pts3d1()[px * 3..px * 3 + 3]);
            }
            row[i] = TrackPoint {
                x: ((f64::from(fx) + self.shift) * sx) as f32,
                y: ((f64::from(fy) + self.shift) * sy) as f32,
                visible: vis.is_none() || visible,
                score: best.score,
                xyz,
            };
        }
        Ok(())
    }
}

/// The track buffer as [`PointTracker::match_into`] writes it.
pub(super) struct Rows<'a> {
    pub(super) points: &'a mut [TrackPoint],
    /// `[frames - cbase, n, k]` Viterbi candidates (empty for the argmax).
    pub(super) cands: &'a mut [Candidate],
    pub(super) base: usize,
    pub(super) cbase: usize,
    pub(super) scratch: &'a mut [TrackPoint],
}

#[cfg(test)]
mod tests {
    use super::{parabola_offset, sample_hwc, to_planar};
    use crate::matcher::DescMap;

    #[test]
    fn both_layouts_sample_the_same_bits() {
        let (c, h, w) = (5, 7, 9);
        let hwc: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 37 % 101) as f32).sin())
            .collect();
        let mut planar = vec![0.0; hwc.len()];
        to_planar(&hwc, c, &mut planar);
        for p in 0..h * w {
            for ch in 0..c {
                assert_eq!(planar[ch * h * w + p], hwc[p * c + ch]);
            }
        }
        let map = DescMap::new(&planar, c, h, w).unwrap();
        let (mut a, mut b) = (vec![0.0; c], vec![0.0; c]);
        for (x, y) in [(0.0, 0.0), (3.3, 2.7), (8.0, 6.0), (-2.0, 9.5), (8.9, 0.1)] {
            map.sample(x, y, &mut a).unwrap();
            sample_hwc(&hwc, c, h, w, x, y, &mut b).unwrap();
            assert_eq!(a, b, "({x}, {y})");
        }
        assert!(sample_hwc(&hwc, c, h, w, f32::NAN, 1.0, &mut b).is_err());
    }

    #[test]
    fn parabola_vertex() {
        assert_eq!(parabola_offset(0.5, 1.0, 0.5), 0.0);
        // Peak of -(x + 1/6)^2-ish samples: the larger left neighbour pulls the vertex left.
        let o = parabola_offset(0.8, 1.0, 0.6);
        assert!((o + 1.0 / 6.0).abs() < 1e-6, "{o}");
        // y = -(x - 0.25)^2: samples at -1, 0, 1.
        let f = |x: f32| -(x - 0.25) * (x - 0.25);
        assert!((parabola_offset(f(-1.0), f(0.0), f(1.0)) - 0.25).abs() < 1e-6);
        // Not a peak, or non-finite: no shift; far vertices are clamped to half a pixel.
        assert_eq!(parabola_offset(1.0, 0.5, 1.0), 0.0);
        assert_eq!(parabola_offset(0.5, 0.5, 0.5), 0.0);
        assert_eq!(parabola_offset(f32::NAN, 1.0, 0.5), 0.0);
        assert_eq!(parabola_offset(1.2, 1.0, 0.0), -0.5);
    }
}
