//! Decoding the matcher's output into tracks.
//!
//! [`Decode::Argmax`] is the paper's: each target frame's cosine argmax on its own.
//! [`Decode::Viterbi`] keeps, per query and target frame, the `k` best local maxima of the
//! cosine map ([`Peaks`]: 3x3 non-maximum suppression, sub-pixel refined like the argmax) and
//! picks one per frame by a dynamic programme along the video, outward from the query frame in
//! both directions (the query point fixed at its own frame):
//!
//! - a candidate costs `(best score - its score) / temperature` (the argmax costs 0);
//! - a step between consecutive frames where the point is visible costs
//!   `min(d, cap)^2 / (2 sigma^2)`, `d` the distance between the two picks in pixels of the
//!   frame scaled to [`REFERENCE_WIDTH`] (so the motion model follows the frame size);
//! - a step into or out of a frame where the visibility head calls the point occluded costs
//!   `occluded_motion` times that: 0 makes such steps free (the head's call as the occluded
//!   state: a point that disappears can be re-found anywhere after the occlusion); the
//!   default, 1, charges them like any other, since with today's visibility head (OA below
//!   the all-visible floor) free steps let tracks jump more often than they re-find a point;
//! - with `stay`, the query's own position is a candidate in every frame (its pixel's cosine
//!   as its score), so a point that does not move can keep its place whatever the peaks.
//!
//! The path minimises the summed cost exactly (Viterbi: `O(frames k^2)` per query). Offline
//! ([`viterbi_chain`] over the whole video) or streaming ([`LagChains`]: fixed-lag smoothing,
//! the same recurrence run frame by frame, each frame final a fixed number of frames later).

use crate::matcher::{column_maxima, Isa};

/// Frame width the motion scale (`sigma`, `cap`) is given at.
pub const REFERENCE_WIDTH: f32 = 256.0;

/// How the matcher's output becomes a track.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decode {
    /// Each target frame's cosine argmax on its own (the paper's tracker).
    Argmax,
    /// A path through each query's candidates along the video (module docs).
    Viterbi(ViterbiParams),
}

impl Decode {
    /// Candidates kept per query and frame (1 for the argmax).
    pub fn candidates(&self) -> usize {
        match self {
            Decode::Argmax => 1,
            Decode::Viterbi(p) => p.k,
        }
    }

    /// Bytes of Viterbi candidates an offline tracker keeps for `queries` queries through
    /// `frames` frames (every frame's, until the path is decoded at the end; 0 for the argmax,
    /// and bounded by the lag, not `frames`, with [`TrackerOptions::lag`](super::TrackerOptions::lag)).
    pub fn offline_candidate_bytes(&self, queries: usize, frames: usize) -> u64 {
        match self {
            Decode::Argmax => 0,
            Decode::Viterbi(p) => (queries as u64)
                .saturating_mul(frames as u64)
                .saturating_mul(p.k as u64)
                .saturating_mul(std::mem::size_of::<Candidate>() as u64),
        }
    }
}

/// The Viterbi decoder's parameters (module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViterbiParams {
    /// Candidates (local maxima of the cosine map) per query and frame.
    pub k: usize,
    /// Motion scale, pixels at [`REFERENCE_WIDTH`].
    pub sigma: f32,
    /// Distance beyond which a jump costs no more, pixels at [`REFERENCE_WIDTH`].
    pub cap: f32,
    /// Cosine units per unit of cost.
    pub temperature: f32,
    /// Share of the motion cost a step into or out of a frame the visibility head calls
    /// occluded pays (0: such steps are free, so the point can be re-found anywhere after an
    /// occlusion; 1: the head's call plays no part in the path).
    pub occluded_motion: f32,
    /// Whether the query's own position (as given) is always among a frame's candidates, with
    /// the cosine of its pixel there, in place of the weakest peak: a point of a still
    /// camera's background can then stay exactly where it was queried even when the map's
    /// peaks lie elsewhere (when a moving object has passed over it, say).
    pub stay: bool,
}

impl Default for ViterbiParams {
    fn default() -> Self {
        // Chosen on four training videos (`examples/tune_decode.rs` on train videos
        // 490-493 of the 256x192 training set; README "Decoding"). With the committed model's
        // visibility head, paying the full motion cost across its occluded calls was better
        // than free steps there (22.26 against 21.42 delta_avg at k 24, sigma 2). With the
        // query's own position among the candidates, static-camera training videos 57.69 ->
        // 57.95 (background jumps 0.18 -> 0.10 %) and moving-camera ones 22.87 -> 22.90; the
        // whole val preset agreed (35.11 -> 35.23).
        ViterbiParams {
            k: 48,
            sigma: 3.0,
            cap: 40.0,
            temperature: 0.03,
            occluded_motion: 1.0,
            stay: true,
        }
    }
}

impl ViterbiParams {
    /// Checks the parameters are usable (finite, positive, `k` at least 1).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.k == 0 || self.k > 64 {
            return Err(format!("viterbi k {} is not in 1..=64", self.k));
        }
        for (v, what) in [
            (self.sigma, "sigma"),
            (self.cap, "cap"),
            (self.temperature, "temperature"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("viterbi {what} {v} is not a positive number"));
            }
        }
        let o = self.occluded_motion;
        if !(o.is_finite() && (0.0..=1.0).contains(&o)) {
            return Err(format!("viterbi occluded motion {o} is not in 0..=1"));
        }
        Ok(())
    }
}

/// One candidate position of a query in a frame: pixels of the original frame, and its cosine.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub x: f32,
    pub y: f32,
    pub score: f32,
    /// The pointmap's 3D position at the candidate (query camera; NaN unless 3D is on).
    pub xyz: [f32; 3],
}

impl Candidate {
    /// No candidate (fewer peaks than `k`): never picked.
    pub const NONE: Candidate = Candidate {
        x: f32::NAN,
        y: f32::NAN,
        score: f32::NEG_INFINITY,
        xyz: [f32::NAN; 3],
    };

    pub fn is_none(&self) -> bool {
        self.score == f32::NEG_INFINITY
    }
}

/// Working memory of [`viterbi_chain`], sized once (`frames x k`).
#[derive(Default)]
pub struct ChainScratch {
    cost: Vec<f32>,
    back: Vec<u32>,
}

/// The best path along one chain of frames, outward from a fixed start point.
///
/// `cands[f]` holds frame `f`'s candidates (`k` each, [`Candidate::NONE`] padding; at least
/// one real candidate per frame), `visible[f]` the visibility call, `start` the query point
/// (visible), `scale` the factor from frame pixels to [`REFERENCE_WIDTH`] pixels. Writes the
/// index of the picked candidate of every frame to `out`. Allocates nothing once `scratch`
/// has grown to the chain's size.
pub fn viterbi_chain(
    start: (f32, f32),
    cands: &[&[Candidate]],
    visible: &[bool],
    p: &ViterbiParams,
    scale: f32,
    scratch: &mut ChainScratch,
    out: &mut [usize],
) {
    let n = cands.len();
    debug_assert_eq!(visible.len(), n);
    debug_assert_eq!(out.len(), n);
    if n == 0 {
        return;
    }
    let k = p.k;
    scratch.cost.clear();
    scratch.cost.resize(n * k, f32::INFINITY);
    scratch.back.clear();
    scratch.back.resize(n * k, 0);
    // Frame 0: from the start point.
    chain_first(
        start,
        cands[0],
        visible[0],
        p,
        scale,
        &mut scratch.cost[..k],
    );
    for f in 1..n {
        let (prev, cur) = scratch.cost.split_at_mut(f * k);
        chain_step(
            &prev[(f - 1) * k..],
            cands[f - 1],
            cands[f],
            !(visible[f] && visible[f - 1]),
            p,
            scale,
            &mut cur[..k],
            &mut scratch.back[f * k..(f + 1) * k],
        );
    }
    // Backtrack from the cheapest end.
    let mut j = cheapest(&scratch.cost[(n - 1) * k..]);
    for f in (0..n).rev() {
        out[f] = j;
        j = scratch.back[f * k + j] as usize;
    }
}

/// The index of the smallest cost (ties to the lower index).
fn cheapest(cost: &[f32]) -> usize {
    (0..cost.len()).fold(0, |b, i| if cost[i] < cost[b] { i } else { b })
}

fn best_score(cands: &[Candidate]) -> f32 {
    cands
        .iter()
        .map(|c| c.score)
        .fold(f32::NEG_INFINITY, f32::max)
}

fn unary(c: &Candidate, best: f32, p: &ViterbiParams) -> f32 {
    if c.is_none() {
        f32::INFINITY
    } else {
        (best - c.score) / p.temperature
    }
}

fn motion(a: (f32, f32), b: &Candidate, p: &ViterbiParams, scale: f32) -> f32 {
    let (dx, dy) = ((a.0 - b.x) * scale, (a.1 - b.y) * scale);
    (dx * dx + dy * dy).min(p.cap * p.cap) * (1.0 / (2.0 * p.sigma * p.sigma))
}

/// The chain's first frame: each candidate's cost from the start point (`cur`: `k` costs).
fn chain_first(
    start: (f32, f32),
    cands: &[Candidate],
    visible: bool,
    p: &ViterbiParams,
    scale: f32,
    cur: &mut [f32],
) {
    let b0 = best_score(cands);
    for (j, c) in cands[..p.k].iter().enumerate() {
        let m = if visible {
            motion(start, c, p, scale)
        } else if p.occluded_motion > 0.0 {
            p.occluded_motion * motion(start, c, p, scale)
        } else {
            0.0
        };
        cur[j] = unary(c, b0, p) + m;
    }
}

/// One step of the recurrence: frame f's costs `cur` and back-pointers `back` (`k` each) from
/// frame f - 1's costs `prev`; `occluded`: the point is predicted occluded in one of the two
/// frames (the step costs `occluded_motion` times the motion cost).
#[allow(clippy::too_many_arguments)]
fn chain_step(
    prev: &[f32],
    prev_cands: &[Candidate],
    cands: &[Candidate],
    occluded: bool,
    p: &ViterbiParams,
    scale: f32,
    cur: &mut [f32],
    back: &mut [u32],
) {
    let k = p.k;
    let bf = best_score(cands);
    for (j, c) in cands[..k].iter().enumerate() {
        cur[j] = f32::INFINITY;
        back[j] = 0;
        let u = unary(c, bf, p);
        if !u.is_finite() {
            continue;
        }
        let (mut bc, mut bi) = (f32::INFINITY, 0u32);
        for (i, (&pc, pcand)) in prev[..k].iter().zip(&prev_cands[..k]).enumerate() {
            if !pc.is_finite() {
                continue;
            }
            let t = if !occluded {
                pc + motion((pcand.x, pcand.y), c, p, scale)
            } else if p.occluded_motion > 0.0 {
                pc + p.occluded_motion * motion((pcand.x, pcand.y), c, p, scale)
            } else {
                pc
            };
            // Ties go to the lower index (the better-scored candidate).
            if t < bc {
                bc = t;
                bi = i as u32;
            }
        }
        cur[j] = bc + u;
        back[j] = bi;
    }
}

/// Fixed-lag smoothing of the forward chains (streaming Viterbi,
/// [`TrackerOptions::lag`](super::TrackerOptions::lag)): per query, the costs of the newest
/// two chain frames and
/// the back-pointers of the newest `lag + 1`, so memory is `n (lag + 3) k` numbers whatever
/// the stream's length. Frame `c - lag` of a chain is final once chain frame `c` is in: the
/// pick a backtrack from frame `c`'s cheapest candidate reaches. With `lag` at least the
/// chain's length this is the offline path exactly (same recurrence, same ties).
#[derive(Debug)]
pub struct LagChains {
    k: usize,
    lag: usize,
    cost: Vec<f32>,
    back: Vec<u32>,
    /// Per query: chain frames computed so far.
    len: Vec<usize>,
}

impl LagChains {
    /// Chains for `n` queries with `k` candidates per frame.
    pub fn new(n: usize, k: usize, lag: usize) -> Self {
        LagChains {
            k,
            lag,
            cost: vec![f32::INFINITY; n * 2 * k],
            back: vec![0; n * (lag + 1) * k],
            len: vec![0; n],
        }
    }

    /// Room for `n` queries (new ones start with empty chains).
    pub fn grow(&mut self, n: usize) {
        let (k, ring) = (self.k, self.lag + 1);
        if n > self.len.len() {
            self.cost.resize(n * 2 * k, f32::INFINITY);
            self.back.resize(n * ring * k, 0);
            self.len.resize(n, 0);
        }
    }

    /// Empties query `i`'s chain (a slot reused by a new query).
    pub fn reset(&mut self, i: usize) {
        self.len[i] = 0;
    }

    /// The lag.
    pub fn lag(&self) -> usize {
        self.lag
    }

    /// Chain frames query `i` has had.
    pub fn len(&self, i: usize) -> usize {
        self.len[i]
    }

    /// Adds query `i`'s next chain frame: its candidates `cands` and visibility `visible`;
    /// `prev`: the previous chain frame's candidates and visibility (`None` for the first
    /// frame, reached from `start`). Returns the index of the new chain frame.
    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        i: usize,
        start: (f32, f32),
        prev: Option<(&[Candidate], bool)>,
        cands: &[Candidate],
        visible: bool,
        p: &ViterbiParams,
        scale: f32,
    ) -> usize {
        let (k, ring) = (self.k, self.lag + 1);
        let c = self.len[i];
        let costs = &mut self.cost[i * 2 * k..(i + 1) * 2 * k];
        let (a, b) = costs.split_at_mut(k);
        let (prev_cost, cur) = if c.is_multiple_of(2) {
            (&*b, a)
        } else {
            (&*a, b)
        };
        let back = &mut self.back[(i * ring + c % ring) * k..(i * ring + c % ring + 1) * k];
        match prev {
            None => {
                chain_first(start, cands, visible, p, scale, cur);
                back.fill(0);
            }
            Some((pc, pv)) => {
                chain_step(prev_cost, pc, cands, !(visible && pv), p, scale, cur, back)
            }
        }
        self.len[i] = c + 1;
        c
    }

    /// The pick of query `i`'s chain frame `len - count` (the oldest of the newest `count`),
    /// by the same backtrack as [`LagChains::backtrack`], without a buffer.
    pub fn oldest_pick(&self, i: usize, count: usize) -> usize {
        let (k, ring) = (self.k, self.lag + 1);
        let len = self.len[i];
        debug_assert!(count >= 1 && count <= ring && count <= len);
        let c = len - 1;
        let mut j = cheapest(&self.cost[(i * 2 + c % 2) * k..(i * 2 + c % 2 + 1) * k]);
        for f in (len - count + 1..len).rev() {
            j = self.back[(i * ring + f % ring) * k + j] as usize;
        }
        j
    }

    /// Query `i`'s picks for its newest `count` chain frames (`count <= lag + 1`), by a
    /// backtrack from the newest frame's cheapest candidate: `out[m]` is the pick of chain
    /// frame `len - count + m`.
    pub fn backtrack(&self, i: usize, count: usize, out: &mut [usize]) {
        let (k, ring) = (self.k, self.lag + 1);
        let len = self.len[i];
        debug_assert!(count <= ring && count <= len && out.len() >= count);
        if count == 0 {
            return;
        }
        let c = len - 1;
        let cur = &self.cost[(i * 2 + c % 2) * k..(i * 2 + c % 2 + 1) * k];
        let mut j = cheapest(cur);
        for m in (0..count).rev() {
            out[m] = j;
            let f = len - count + m;
            j = self.back[(i * ring + f % ring) * k + j] as usize;
        }
    }
}

/// Non-maximum-suppressed peaks of a score map: the `k` best pixels that are at least every
/// 3x3 neighbour (ties between equal neighbours go to the lower pixel index, so a plateau
/// yields one peak), best first, ties to the lower index. `out` gets `(pixel, score)`.
pub fn peaks(scores: &[f32], w: usize, h: usize, k: usize, out: &mut Vec<(u32, f32)>) {
    debug_assert_eq!(scores.len(), w * h);
    out.clear();
    if k == 0 {
        return;
    }
    for y in 0..h {
        let row = y * w;
        for x in 0..w {
            let p = row + x;
            let s = scores[p];
            if s.is_nan() {
                continue;
            }
            // The k-th best so far: a pixel below it cannot enter.
            if out.len() == k && s <= out[k - 1].1 {
                continue;
            }
            let mut peak = true;
            'n: for dy in -1i32..=1 {
                let yy = y as i32 + dy;
                if yy < 0 || yy >= h as i32 {
                    continue;
                }
                for dx in -1i32..=1 {
                    let xx = x as i32 + dx;
                    if (dx == 0 && dy == 0) || xx < 0 || xx >= w as i32 {
                        continue;
                    }
                    let q = yy as usize * w + xx as usize;
                    let t = scores[q];
                    if t > s || (t == s && q < p) {
                        peak = false;
                        break 'n;
                    }
                }
            }
            if !peak {
                continue;
            }
            // Insert keeping best first; equal scores keep scan (index) order.
            let at = out.partition_point(|&(_, v)| v >= s);
            if out.len() == k {
                out.pop();
            }
            out.insert(at, (p as u32, s));
        }
    }
}

/// [`peaks`], fast: the same output, bit for bit, from far fewer pixel visits. The map is
/// cut into blocks of [`PeakSearch::BLOCK`] x [`PeakSearch::BLOCK`] pixels; a first pass takes
/// each block's maximum (column maxima over each band of rows, element-wise, so it
/// vectorises; then one 8-wide reduction per block) and a histogram of them. The blocks whose
/// maxima are among the highest (about [`PeakSearch::FIRST`], by the histogram) are searched
/// first, so the `k` best peaks are found early and the k-th's score becomes a threshold every
/// other block's maximum is compared with: a block below it cannot hold a peak that ranks and
/// is skipped whole. Which blocks go first changes only the speed, never the result
/// (insertion orders by score, then index). Buffers are sized by [`PeakSearch::new`]; a search
/// allocates nothing.
#[derive(Debug)]
pub struct PeakSearch {
    /// Per band of rows: each column's largest score (NaN ignored; -inf when none).
    cols: Vec<f32>,
    /// Per block: its largest score.
    blocks: Vec<f32>,
    /// Histogram of the finite block maxima.
    bins: Vec<u32>,
    /// Instruction set of the first pass ([`column_maxima`]).
    isa: Isa,
}

impl Default for PeakSearch {
    /// Empty buffers (they grow to the first map searched).
    fn default() -> Self {
        Self::new(0, 0)
    }
}

impl PeakSearch {
    /// Block side, pixels (the matcher's band of rows: its column maxima are this pass's).
    pub const BLOCK: usize = crate::matcher::MAP_BAND;
    /// Blocks to search first (at least; by the histogram).
    pub const FIRST: usize = 16;
    const BINS: usize = 256;

    /// Buffers for `w x h` maps.
    pub fn new(w: usize, h: usize) -> Self {
        let bands = h.div_ceil(Self::BLOCK);
        PeakSearch {
            cols: vec![f32::NEG_INFINITY; bands * w],
            blocks: vec![f32::NEG_INFINITY; bands * w.div_ceil(Self::BLOCK)],
            bins: vec![0; Self::BINS],
            isa: Isa::detect(),
        }
    }

    /// [`peaks`] of `scores` (`w x h`) into `out`.
    pub fn find(
        &mut self,
        scores: &[f32],
        w: usize,
        h: usize,
        k: usize,
        out: &mut Vec<(u32, f32)>,
    ) {
        debug_assert_eq!(scores.len(), w * h);
        const B: usize = PeakSearch::BLOCK;
        let bands = h.div_ceil(B);
        if self.cols.len() < bands * w {
            // A map larger than the buffers were made for (not the tracker's case).
            *self = Self::new(w, h);
        }
        // Pass 1: each band's column maxima (NaN ignored: `v > m` is false for it).
        for band in 0..bands {
            let cols = &mut self.cols[band * w..(band + 1) * w];
            column_maxima(self.isa, scores, w, band * B..((band + 1) * B).min(h), cols);
        }
        let cols = std::mem::take(&mut self.cols);
        self.find_with_columns(scores, &cols[..bands * w], w, h, k, out);
        self.cols = cols;
    }

    /// [`PeakSearch::find`] with the first pass's column maxima given: `cols` holds, per band
    /// of [`PeakSearch::BLOCK`] rows, each column's largest score (as
    /// [`Matcher::score_maps`](crate::matcher::Matcher::score_maps) writes them beside the
    /// map). The same peaks as `find`.
    pub fn find_with_columns(
        &mut self,
        scores: &[f32],
        cols: &[f32],
        w: usize,
        h: usize,
        k: usize,
        out: &mut Vec<(u32, f32)>,
    ) {
        debug_assert_eq!(scores.len(), w * h);
        assert_eq!(cols.len(), h.div_ceil(Self::BLOCK) * w);
        out.clear();
        if k == 0 || w == 0 || h == 0 {
            return;
        }
        let (bands, gx) = (h.div_ceil(Self::BLOCK), w.div_ceil(Self::BLOCK));
        if self.blocks.len() < bands * gx || self.bins.len() != Self::BINS {
            // A map larger than the buffers were made for (not the tracker's case; `find` has
            // sized them already).
            *self = Self::new(w, h);
        }
        const B: usize = PeakSearch::BLOCK;
        // Block maxima and their range.
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for band in 0..bands {
            let cols = &cols[band * w..(band + 1) * w];
            for (g, block) in cols.chunks(B).enumerate() {
                let m = block
                    .iter()
                    .fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
                self.blocks[band * gx + g] = m;
                if m.is_finite() {
                    lo = lo.min(m);
                    hi = hi.max(m);
                }
            }
        }
        let blocks = &self.blocks[..bands * gx];
        // The histogram's cut: blocks with maxima in the bins from `cut` up go first.
        let cut = if hi > lo {
            let scale = (Self::BINS - 1) as f32 / (hi - lo);
            self.bins.fill(0);
            for &m in blocks.iter().filter(|m| m.is_finite()) {
                self.bins[(((m - lo) * scale) as usize).min(Self::BINS - 1)] += 1;
            }
            let (mut count, mut b) = (0, Self::BINS);
            while b > 0 && count < Self::FIRST as u32 {
                b -= 1;
                count += self.bins[b];
            }
            lo + b as f32 / scale
        } else {
            f32::NEG_INFINITY
        };
        let visit = |r: usize, out: &mut Vec<(u32, f32)>| {
            let (band, g) = (r / gx, r % gx);
            let (x0, x1) = (g * B, ((g + 1) * B).min(w));
            for y in band * B..((band + 1) * B).min(h) {
                if x0 >= 1 && x0 + B < w && y >= 1 && y + 1 < h {
                    // A whole row of the block with every neighbour inside the map: its
                    // peaks as a bit mask, branch-free, then only those ranked.
                    let mut bits = row_peaks(scores, w, x0, y);
                    while bits != 0 {
                        let x = x0 + bits.trailing_zeros() as usize;
                        bits &= bits - 1;
                        rank_insert(scores, k, y * w + x, out);
                    }
                } else {
                    for x in x0..x1 {
                        peak_insert(scores, w, h, k, (x, y), out);
                    }
                }
            }
        };
        // Pass 2: the best blocks first, then every other block that may still hold a ranking
        // peak.
        for (r, &m) in blocks.iter().enumerate() {
            if m >= cut {
                visit(r, out);
            }
        }
        for (r, &m) in blocks.iter().enumerate() {
            if m >= cut || (out.len() == k && m < out[k - 1].1) {
                continue;
            }
            visit(r, out);
        }
    }
}

/// Whether (x, y) of `scores` is a peak: no 3x3 neighbour above it, and no equal one at a
/// lower index. NaN is never a peak.
#[inline(always)]
fn is_peak(scores: &[f32], w: usize, h: usize, (x, y): (usize, usize)) -> bool {
    let p = y * w + x;
    let s = scores[p];
    if s.is_nan() {
        return false;
    }
    for yy in y.saturating_sub(1)..(y + 2).min(h) {
        for xx in x.saturating_sub(1)..(x + 2).min(w) {
            let q = yy * w + xx;
            if q == p {
                continue;
            }
            let t = scores[q];
            if t > s || (t == s && q < p) {
                return false;
            }
        }
    }
    true
}

/// [`is_peak`] for the [`PeakSearch::BLOCK`] pixels from (x0, y) rightwards, as bit `i` for
/// pixel (x0 + i, y); every 3x3 neighbour must lie inside the map (1 <= x0, x0 + BLOCK < w,
/// 1 <= y < h - 1). The same rule without branches: a neighbour at a lower index (the row
/// above, the left one) kills at an equal score, one at a higher index only above it; NaN
/// never kills and is never a peak.
#[inline(always)]
#[allow(clippy::neg_cmp_op_on_partial_ord)] // the negations are the rule: NaN never kills
fn row_peaks(scores: &[f32], w: usize, x0: usize, y: usize) -> u32 {
    const B: usize = PeakSearch::BLOCK;
    let up: &[f32; B + 2] = scores[(y - 1) * w + x0 - 1..][..B + 2].try_into().unwrap();
    let mid: &[f32; B + 2] = scores[y * w + x0 - 1..][..B + 2].try_into().unwrap();
    let dn: &[f32; B + 2] = scores[(y + 1) * w + x0 - 1..][..B + 2].try_into().unwrap();
    let mut bits = 0u32;
    for i in 0..B {
        let s = mid[i + 1];
        #[allow(clippy::eq_op)] // `s == s`: false for NaN
        let peak = (s == s)
            & !(up[i] >= s)
            & !(up[i + 1] >= s)
            & !(up[i + 2] >= s)
            & !(mid[i] >= s)
            & !(mid[i + 2] > s)
            & !(dn[i] > s)
            & !(dn[i + 1] > s)
            & !(dn[i + 2] > s);
        bits |= u32::from(peak) << i;
    }
    bits
}

/// Inserts peak `p` into `out` (at most `k`, ordered by score descending then index
/// ascending) if it ranks, in whatever order peaks come.
#[inline(always)]
fn rank_insert(scores: &[f32], k: usize, p: usize, out: &mut Vec<(u32, f32)>) {
    let (p, s) = (p as u32, scores[p]);
    let before = |&(i, v): &(u32, f32)| v > s || (v == s && i < p);
    if out.len() == k && before(&out[k - 1]) {
        return;
    }
    let at = out.partition_point(before);
    if out.len() == k {
        out.pop();
    }
    out.insert(at, (p, s));
}

/// [`PeakSearch::find`]'s step at (x, y): inserts it into `out` (as [`rank_insert`]) if it is
/// a peak that ranks, in whatever order pixels come.
#[inline(always)]
fn peak_insert(
    scores: &[f32],
    w: usize,
    h: usize,
    k: usize,
    (x, y): (usize, usize),
    out: &mut Vec<(u32, f32)>,
) {
    let p = y * w + x;
    let s = scores[p];
    let before = |&(i, v): &(u32, f32)| v > s || (v == s && i < p as u32);
    if out.len() == k && before(&out[k - 1]) {
        return;
    }
    if is_peak(scores, w, h, (x, y)) {
        rank_insert(scores, k, p, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cand(x: f32, y: f32, score: f32) -> Candidate {
        Candidate {
            x,
            y,
            score,
            xyz: [f32::NAN; 3],
        }
    }

    /// Every path enumerated: the cost of picking `path` (the module's definition, written
    /// out again).
    fn path_cost(
        start: (f32, f32),
        cands: &[Vec<Candidate>],
        visible: &[bool],
        p: &ViterbiParams,
        scale: f32,
        path: &[usize],
    ) -> f32 {
        let mut total = 0.0f32;
        let mut prev = start;
        let mut prev_vis = true;
        for (f, &j) in path.iter().enumerate() {
            let c = cands[f][j];
            if c.is_none() {
                return f32::INFINITY;
            }
            let best = cands[f].iter().map(|c| c.score).fold(f32::MIN, f32::max);
            total += (best - c.score) / p.temperature;
            let d2 = ((prev.0 - c.x) * scale).powi(2) + ((prev.1 - c.y) * scale).powi(2);
            let m = d2.min(p.cap * p.cap) / (2.0 * p.sigma * p.sigma);
            if visible[f] && prev_vis {
                total += m;
            } else {
                total += p.occluded_motion * m;
            }
            prev = (c.x, c.y);
            prev_vis = visible[f];
        }
        total
    }

    fn lcg(s: &mut u64) -> f32 {
        *s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*s >> 40) as f32 / (1u64 << 24) as f32
    }

    #[test]
    fn viterbi_matches_brute_force() {
        let mut seed = 7u64;
        for case in 0..200 {
            let k = 1 + case % 4;
            let n = 1 + (case / 4) % 5;
            let p = ViterbiParams {
                k,
                sigma: 2.0 + 6.0 * lcg(&mut seed),
                cap: 5.0 + 40.0 * lcg(&mut seed),
                temperature: 0.01 + 0.1 * lcg(&mut seed),
                // Free occluded steps, the full motion cost, or a share of it.
                occluded_motion: [0.0, 1.0, lcg(&mut seed)][case % 3],
                stay: false,
            };
            let scale = 0.5 + lcg(&mut seed);
            let cands: Vec<Vec<Candidate>> = (0..n)
                .map(|_| {
                    (0..k)
                        .map(|j| {
                            // Some frames have fewer real peaks than k.
                            if j > 0 && lcg(&mut seed) < 0.15 {
                                Candidate::NONE
                            } else {
                                cand(60.0 * lcg(&mut seed), 40.0 * lcg(&mut seed), lcg(&mut seed))
                            }
                        })
                        .collect()
                })
                .collect();
            let visible: Vec<bool> = (0..n).map(|_| lcg(&mut seed) < 0.8).collect();
            let start = (30.0, 20.0);
            let refs: Vec<&[Candidate]> = cands.iter().map(|c| c.as_slice()).collect();
            let mut out = vec![0; n];
            viterbi_chain(
                start,
                &refs,
                &visible,
                &p,
                scale,
                &mut ChainScratch::default(),
                &mut out,
            );
            // Enumerate all k^n paths.
            let mut best = f32::INFINITY;
            let mut path = vec![0usize; n];
            loop {
                best = best.min(path_cost(start, &cands, &visible, &p, scale, &path));
                let mut f = 0;
                while f < n {
                    path[f] += 1;
                    if path[f] < k {
                        break;
                    }
                    path[f] = 0;
                    f += 1;
                }
                if f == n {
                    break;
                }
            }
            let got = path_cost(start, &cands, &visible, &p, scale, &out);
            assert!(
                (got - best).abs() <= 1e-3 * best.abs().max(1.0),
                "case {case}: viterbi {got} vs brute force {best} ({out:?})"
            );
        }
    }

    #[test]
    fn viterbi_prefers_the_near_candidate_and_jumps_after_occlusion() {
        let p = ViterbiParams {
            k: 2,
            sigma: 3.0,
            cap: 40.0,
            temperature: 0.05,
            occluded_motion: 0.0,
            stay: false,
        };
        // Frame 0: a distractor 30 px away scores a little higher than the true point 1 px
        // away: the path takes the near one.
        let f0 = [cand(40.0, 10.0, 0.9), cand(11.0, 10.0, 0.88)];
        let mut out = [9; 1];
        let mut s = ChainScratch::default();
        viterbi_chain((10.0, 10.0), &[&f0], &[true], &p, 1.0, &mut s, &mut out);
        assert_eq!(out, [1]);
        // With the frame predicted occluded, the step is free: the best score wins, and the
        // next visible frame is free of the start point too.
        let f1 = [cand(80.0, 10.0, 0.9), cand(12.0, 10.0, 0.5)];
        let mut out = [9; 2];
        viterbi_chain(
            (10.0, 10.0),
            &[&f0, &f1],
            &[false, true],
            &p,
            1.0,
            &mut s,
            &mut out,
        );
        assert_eq!(out, [0, 0]);
        // A far jump costs at most the cap: a much better score 100 px away wins.
        let f2 = [cand(200.0, 10.0, 0.99), cand(11.0, 10.0, 0.2)];
        let mut out = [9; 1];
        viterbi_chain((10.0, 10.0), &[&f2], &[true], &p, 1.0, &mut s, &mut out);
        // cap^2 / (2 sigma^2) = 88.9 vs (0.99 - 0.2) / 0.05 = 15.8 + 1/18: the near one.
        assert_eq!(out, [1]);
        let q = ViterbiParams { cap: 5.0, ..p };
        viterbi_chain((10.0, 10.0), &[&f2], &[true], &q, 1.0, &mut s, &mut out);
        // cap 5: 25 / 18 = 1.4 < 15.8: the far, better one.
        assert_eq!(out, [0]);
    }

    #[test]
    fn peaks_are_local_maxima_best_first() {
        #[rustfmt::skip]
        let m = [
            0.1, 0.2, 0.1, 0.0, 0.5,
            0.2, 0.9, 0.2, 0.0, 0.4,
            0.1, 0.2, 0.1, 0.3, 0.0,
            0.7, 0.7, 0.0, 0.0, 0.0,
        ];
        let mut out = Vec::new();
        peaks(&m, 5, 4, 8, &mut out);
        // 0.9 at 6; the 0.7 plateau at 15/16 gives one peak (15, the lower index); 0.5 at 4;
        // 0.3 at 13 (its neighbours 0.4 at 9 is higher: not a peak); 0.0 cells are not
        // peaks (neighbours above).
        assert_eq!(out, vec![(6, 0.9), (15, 0.7), (4, 0.5)]);
        peaks(&m, 5, 4, 2, &mut out);
        assert_eq!(out, vec![(6, 0.9), (15, 0.7)]);
        // The global maximum is always the first peak.
        let mut seed = 3u64;
        for _ in 0..50 {
            let v: Vec<f32> = (0..7 * 5).map(|_| lcg(&mut seed)).collect();
            peaks(&v, 7, 5, 4, &mut out);
            let arg = (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b });
            assert_eq!(out[0].0 as usize, arg);
            assert!(out.windows(2).all(|w| w[0].1 >= w[1].1));
        }
    }

    /// The peak search against the definition, pixel by pixel: every
    /// pixel at least each 3x3 neighbour (ties to the lower index), best first, ties to the
    /// lower index, the first k; on maps with plateaus (quantised scores), NaNs, one-pixel
    /// and narrow maps.
    #[test]
    fn peaks_match_the_definition() {
        let mut seed = 11u64;
        // One search reused across sizes (it grows when a map is larger than its buffers).
        let mut search = PeakSearch::new(4, 4);
        for &(w, h) in &[
            (1usize, 1usize),
            (5, 4),
            (16, 3),
            (37, 23),
            (64, 9),
            (3, 40),
            (256, 40),
            (100, 70),
        ] {
            for levels in [0u32, 4, 50] {
                for k in [1usize, 3, 24, 48] {
                    // Noise (many peaks), or a smooth field (few, as cosine maps have).
                    let smooth = k == 3 || k == 48;
                    let v: Vec<f32> = (0..w * h)
                        .map(|p| {
                            let x = if smooth {
                                let (px, py) = ((p % w) as f32, (p / w) as f32);
                                0.5 + 0.25 * (px * 0.21).sin() * (py * 0.17).cos()
                                    + 0.2 * (px * 0.05 + py * 0.09).sin()
                            } else {
                                lcg(&mut seed)
                            };
                            if smooth && p % 97 == 5 {
                                f32::NEG_INFINITY
                            } else if x < 0.02 {
                                f32::NAN
                            } else if levels > 0 {
                                (x * levels as f32).floor() / levels as f32
                            } else {
                                x
                            }
                        })
                        .collect();
                    let mut want: Vec<(u32, f32)> = (0..w * h)
                        .filter(|&p| {
                            let s = v[p];
                            if s.is_nan() {
                                return false;
                            }
                            let (x, y) = ((p % w) as i64, (p / w) as i64);
                            (-1..=1i64).all(|dy| {
                                (-1..=1i64).all(|dx| {
                                    let (xx, yy) = (x + dx, y + dy);
                                    if (dx, dy) == (0, 0)
                                        || xx < 0
                                        || yy < 0
                                        || xx >= w as i64
                                        || yy >= h as i64
                                    {
                                        return true;
                                    }
                                    let q = (yy * w as i64 + xx) as usize;
                                    !(v[q] > s || (v[q] == s && q < p))
                                })
                            })
                        })
                        .map(|p| (p as u32, v[p]))
                        .collect();
                    want.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                    want.truncate(k);
                    let mut got = Vec::new();
                    peaks(&v, w, h, k, &mut got);
                    assert_eq!(got, want, "{w}x{h} levels {levels} k {k}");
                    let mut fast = Vec::new();
                    search.find(&v, w, h, k, &mut fast);
                    assert_eq!(fast, want, "PeakSearch {w}x{h} levels {levels} k {k}");
                    // From given column maxima (as the matcher writes them beside the maps).
                    let bands = h.div_ceil(PeakSearch::BLOCK);
                    let mut cols = vec![0.0f32; bands * w];
                    for (band, c) in cols.chunks_mut(w).enumerate() {
                        let rows =
                            band * PeakSearch::BLOCK..((band + 1) * PeakSearch::BLOCK).min(h);
                        column_maxima(Isa::Scalar, &v, w, rows, c);
                    }
                    search.find_with_columns(&v, &cols, w, h, k, &mut fast);
                    assert_eq!(fast, want, "given columns {w}x{h} levels {levels} k {k}");
                }
            }
        }
    }

    /// The branch-free row test is `is_peak` on every interior row of maps with ties (few
    /// levels), NaN, infinities and signed zeros.
    #[test]
    fn row_peaks_is_is_peak() {
        let mut seed = 5u64;
        let (w, h) = (41usize, 13usize);
        for levels in [0u32, 2, 3, 7] {
            let v: Vec<f32> = (0..w * h)
                .map(|_| {
                    let x = lcg(&mut seed);
                    match (x * 40.0) as u32 {
                        0 => f32::NAN,
                        1 => f32::INFINITY,
                        2 => f32::NEG_INFINITY,
                        3 => -0.0,
                        4 => 0.0,
                        _ if levels > 0 => (x * levels as f32).floor() / levels as f32,
                        _ => x,
                    }
                })
                .collect();
            let mut found = 0;
            for y in 1..h - 1 {
                for x0 in 1..w - PeakSearch::BLOCK {
                    let bits = row_peaks(&v, w, x0, y);
                    for i in 0..PeakSearch::BLOCK {
                        let want = is_peak(&v, w, h, (x0 + i, y));
                        assert_eq!(
                            bits >> i & 1 == 1,
                            want,
                            "levels {levels} ({}, {y})",
                            x0 + i
                        );
                        found += usize::from(want);
                    }
                }
            }
            assert!(found > 0, "levels {levels}: no peak tested");
        }
    }

    #[test]
    fn params_are_checked() {
        assert!(ViterbiParams::default().validate().is_ok());
        let bad = ViterbiParams {
            sigma: f32::NAN,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().contains("sigma"));
        let bad = ViterbiParams {
            k: 0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        for o in [-0.1, 1.5, f32::NAN] {
            let bad = ViterbiParams {
                occluded_motion: o,
                ..Default::default()
            };
            assert!(bad.validate().unwrap_err().contains("occluded motion"));
        }
    }
}
