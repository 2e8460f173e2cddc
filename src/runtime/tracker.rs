//! The PointSt3R tracker on the Rust runtime: the paper's procedure, as the reference tracker
//! (`models/pointst3r_net/tracker.py`) runs it, fed frame by frame.
//!
//! Every frame is decoded, resized, normalised and encoded once. For each query frame q and
//! every other frame t, the decoder runs on (q, t) with q as view 1; each query's descriptor is
//! bilinearly sampled from view 1's map at the query point, matched by cosine against every
//! pixel of view 2's map (argmax), and the query is visible in t when view 1's visibility logit
//! at the query pixel is positive (sigmoid > 0.5). In the query frame itself a track is the
//! query point, visible. With 3D on, the pointmap graph runs too and each point gets its 3D
//! position in the query frame's camera (view 2's `pts3d2` at the match; the query frame's
//! own point from view 1's `pts3d1` at the query pixel, of the latest pair run).
//!
//! Streaming: [`PointTracker::push_frame`] tracks every query whose query frame has arrived
//! into the new frame, and when a frame is some queries' query frame, tracks those queries
//! back through the frames already seen (their tokens are kept for that: 196 KB per frame for
//! the small model, 3 MB at full size). Once the last query frame has arrived only the query
//! frames' tokens are kept. The track buffer holds one [`TrackPoint`] (28 bytes) per query and
//! frame: every frame's by default (so [`PointTracker::tracks`] can return them all), or, with
//! [`TrackerOptions::history`] = `Some(k)`, once every query frame has arrived only the last
//! `k` to `2k` frames' (read [`PointTracker::frame`] as frames arrive), so memory stays flat
//! however long the stream (`examples/soak.rs` measures).
//! Batch: [`PointTracker::push_frames`] encodes several frames at once, two (or
//! [`TrackerOptions::threads`]) in flight.
//!
//! Coordinates: queries and tracks are raster-convention pixels of the original frames; the
//! network works in its input size with pixel centres at integers, so a point maps to the
//! network as `x * W_in / W - 0.5` and a matched pixel `j` maps back to `(j + 0.5) * W / W_in`
//! (tapnet's convention; [`PixelConvention::PointSt3R`] has the paper scripts' `x * W_in / W`
//! and `j * W / W_in` instead).
//!
//! ```no_run
//! use pointst3r::runtime::{Bundle, Network, PointTracker, Query, TrackerOptions};
//! # fn main() -> pointst3r::Result<()> {
//! let net = Network::load(&Bundle::open("models/pointst3r-small")?)?;
//! let queries = [Query { t: 0, x: 120.0, y: 80.0 }];
//! let mut tracker = PointTracker::new(net.into(), (640, 480), &queries, TrackerOptions::default())?;
//! # let camera: Vec<image::RgbImage> = vec![];
//! for frame in camera {
//!     let t = tracker.push_frame(&frame)?;
//!     let p = tracker.frame(t).expect("the newest frame is kept")[0];
//!     println!("frame {t}: ({:.1}, {:.1}) visible {}", p.x, p.y, p.visible);
//! }
//! # Ok(()) }
//! ```

use std::sync::Arc;

use ndarray::{Array2, Array3};

use std::ops::Deref;

use super::net::{Frame, LoadOptions, Network, PairOutputs, PointmapOutputs, Session, Tokens};
use crate::data::Video;
use crate::error::{Error, Result};
use crate::eval::{Prediction, Tracker};
use crate::matcher::{DescMap, Matcher};
use crate::metrics::QuerySet;

/// A point to track: frame index `t` and (x, y) in raster pixels of that frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Query {
    pub t: usize,
    pub x: f32,
    pub y: f32,
}

/// One query in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackPoint {
    /// Position, raster pixels of the original frame.
    pub x: f32,
    pub y: f32,
    /// The visibility head's call (sigmoid(logit) > 0.5).
    pub visible: bool,
    /// Cosine similarity of the match (1 in the query frame).
    pub score: f32,
    /// 3D position in the query frame's camera (NaN unless 3D is on).
    pub xyz: [f32; 3],
}

impl TrackPoint {
    /// Not computed yet (the query's frame has not arrived).
    pub const PENDING: TrackPoint = TrackPoint {
        x: f32::NAN,
        y: f32::NAN,
        visible: false,
        score: f32::NAN,
        xyz: [f32::NAN; 3],
    };

    /// Whether this point has been computed.
    pub fn is_pending(&self) -> bool {
        self.x.is_nan()
    }
}

/// Tracker settings.
#[derive(Clone, Copy, Debug)]
pub struct TrackerOptions {
    /// Also run the pointmap graph and fill [`TrackPoint::xyz`].
    pub three_d: bool,
    /// Sub-pixel refinement: a parabola through the cosine scores of the match's neighbours,
    /// per axis (off in the paper's procedure).
    pub refine: bool,
    /// Pairs (and frames) in flight at once, one worker thread each.
    pub threads: usize,
    /// Frames to reserve room for (streaming: avoids growing the track buffer).
    pub frames_hint: usize,
    /// Frames of points kept for [`PointTracker::frame`] once every query frame has arrived:
    /// `None` keeps every frame's (needed by [`PointTracker::tracks`]); `Some(k)` keeps at
    /// least the last `max(k, 1)` and at most `2 max(k, 1)` frames' points, dropping older ones
    /// a block at a time, so the track buffer stops growing. Until the last query frame has
    /// arrived every frame is kept, since queries starting later are tracked back through them.
    pub history: Option<usize>,
    /// How query and track coordinates map to the network's pixels.
    pub convention: PixelConvention,
}

/// How a point of the original frame maps to the network's input (`W x H` to `W_in x H_in`)
/// and a matched network pixel `j` back.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PixelConvention {
    /// tapnet's raster convention: (0, 0) is the top-left corner of the top-left pixel and the
    /// resize keeps pixel areas, so `x_in = x * W_in / W - 0.5` (network pixel centres at
    /// integers) and `x = (j + 0.5) * W / W_in`.
    #[default]
    Raster,
    /// PointSt3R's evaluation scripts: coordinates have pixel centres at integers in both
    /// sizes and are scaled without a half-pixel shift: `x_in = x * W_in / W`,
    /// `x = j * W / W_in`.
    PointSt3R,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        TrackerOptions {
            three_d: false,
            refine: false,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            frames_hint: 0,
            history: None,
            convention: PixelConvention::Raster,
        }
    }
}

impl TrackerOptions {
    /// What the network needs to be loaded with for these options.
    pub fn load_options(&self) -> LoadOptions {
        LoadOptions {
            pointmap: self.three_d,
            ..Default::default()
        }
    }
}

/// Queries sharing a query frame.
struct Group {
    frame: usize,
    rows: Vec<usize>,
    /// Query points as given (raster pixels of the original frame).
    orig: Vec<(f32, f32)>,
    /// Query points in network pixels (centres at integers).
    net_xy: Vec<(f32, f32)>,
    /// Flat index of each query's pixel (clamped, truncated) in the network's maps.
    pixel: Vec<usize>,
}

/// The per-pair hot path: sampling, matching, bookkeeping. Every buffer is sized up front.
struct PairMatcher {
    matcher: Matcher,
    planar2: Vec<f32>,
    channels: usize,
    width: usize,
    height: usize,
    planar: bool,
    refine: bool,
    /// Added to a matched network pixel before scaling back (0.5 for [`PixelConvention::Raster`]).
    shift: f64,
    /// Original pixels per network pixel.
    scale: (f64, f64),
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
    fn cosine(&self, m: &[f32], q: &[f32], p: usize) -> f32 {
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
    fn run(
        &mut self,
        group: &Group,
        out: &PairOutputs,
        pm: Option<&PointmapOutputs>,
        row: &mut [TrackPoint],
        query_row: &mut [TrackPoint],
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
        self.matcher.top_k(&map2, n)?;
        let vis = out.vis1();
        let (sx, sy) = self.scale;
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

/// Tracks a fixed set of queries through frames fed one at a time (or several at once).
pub struct PointTracker {
    net: Arc<Network>,
    opts: TrackerOptions,
    frame_size: (u32, u32),
    n: usize,
    groups: Vec<Group>,
    /// Frames pushed so far.
    frames: usize,
    /// `(frame, tokens)` of the frames whose encoder tokens may still be needed (module docs),
    /// by frame.
    tokens: Vec<(usize, Tokens)>,
    /// `[frames - base, n]`, frame-major: the points of frames `base..frames`.
    points: Vec<TrackPoint>,
    /// First frame whose points are kept (> 0 only with [`TrackerOptions::history`]).
    base: usize,
    /// Where a dropped query frame's own point (its 3D estimate) is written.
    scratch: Vec<TrackPoint>,
    sessions: Vec<Session>,
    pm: PairMatcher,
    on_pair: Option<Box<dyn FnMut() + Send>>,
}

impl PointTracker {
    /// A tracker for `queries` on frames of `frame_size` (width, height) pixels. Queries must
    /// be finite and inside the frame (0 <= x <= width, 0 <= y <= height).
    pub fn new(
        net: Arc<Network>,
        frame_size: (u32, u32),
        queries: &[Query],
        opts: TrackerOptions,
    ) -> Result<Self> {
        let (fw, fh) = frame_size;
        if fw == 0 || fh == 0 {
            return Err(Error::Invalid(format!("frame size {fw}x{fh} is empty")));
        }
        if opts.three_d && !net.has_pointmap() {
            return Err(Error::Invalid(
                "3D output needs the network loaded with the pointmap graph \
                 (Network::load_with(.., LoadOptions { pointmap: true }))"
                    .into(),
            ));
        }
        let (w, h) = net.input_size();
        let (wi, hi) = (w as usize, h as usize);
        let (sx, sy) = (f64::from(w) / f64::from(fw), f64::from(h) / f64::from(fh));
        let shift = match opts.convention {
            PixelConvention::Raster => 0.5,
            PixelConvention::PointSt3R => 0.0,
        };
        let mut groups: Vec<Group> = Vec::new();
        for (i, q) in queries.iter().enumerate() {
            if !(q.x.is_finite() && q.y.is_finite()) {
                return Err(Error::Invalid(format!(
                    "query {i} (t {}, x {}, y {}) is not finite",
                    q.t, q.x, q.y
                )));
            }
            if q.x < 0.0 || q.y < 0.0 || q.x > fw as f32 || q.y > fh as f32 {
                return Err(Error::Invalid(format!(
                    "query {i} (t {}, x {}, y {}) is outside the {fw}x{fh} frame",
                    q.t, q.x, q.y
                )));
            }
            let x = (f64::from(q.x) * sx - shift) as f32;
            let y = (f64::from(q.y) * sy - shift) as f32;
            let px = x.clamp(0.0, (wi - 1) as f32).floor() as usize;
            let py = y.clamp(0.0, (hi - 1) as f32).floor() as usize;
            let g = match groups.iter().position(|g| g.frame == q.t) {
                Some(g) => g,
                None => {
                    groups.push(Group {
                        frame: q.t,
                        rows: Vec::new(),
                        orig: Vec::new(),
                        net_xy: Vec::new(),
                        pixel: Vec::new(),
                    });
                    groups.len() - 1
                }
            };
            let g = &mut groups[g];
            g.rows.push(i);
            g.orig.push((q.x, q.y));
            g.net_xy.push((x, y));
            g.pixel.push(py * wi + px);
        }
        groups.sort_by_key(|g| g.frame);
        let max_group = groups.iter().map(|g| g.rows.len()).max().unwrap_or(0);
        let c = net.desc_dim();
        let planar_len = if net.planar() { 0 } else { wi * hi * c };
        let pm = PairMatcher {
            matcher: Matcher::new(max_group.max(1), c, 1)?,
            planar2: vec![0.0; planar_len],
            channels: c,
            width: wi,
            height: hi,
            planar: net.planar(),
            refine: opts.refine,
            shift,
            scale: (1.0 / sx, 1.0 / sy),
        };
        let sessions = (0..opts.threads.max(1))
            .map(|_| net.session())
            .collect::<Result<Vec<_>>>()?;
        let n = queries.len();
        Ok(PointTracker {
            net,
            opts,
            frame_size,
            n,
            groups,
            frames: 0,
            tokens: Vec::new(),
            points: Vec::with_capacity(
                opts.history
                    .map_or(opts.frames_hint, |k| opts.frames_hint.min(2 * k.max(1)))
                    * n,
            ),
            base: 0,
            scratch: vec![TrackPoint::PENDING; n],
            sessions,
            pm,
            on_pair: None,
        })
    }

    /// Calls `f` after every decoded pair (progress bars).
    pub fn on_pair(&mut self, f: impl FnMut() + Send + 'static) {
        self.on_pair = Some(Box::new(f));
    }

    /// The network.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// Number of queries.
    pub fn num_queries(&self) -> usize {
        self.n
    }

    /// Frames pushed so far.
    pub fn num_frames(&self) -> usize {
        self.frames
    }

    /// Frame `t`'s encoder tokens, while they are kept: every frame's until the last query
    /// frame has arrived (queries starting later are tracked back through them), after that
    /// only the query frames'.
    pub fn tokens(&self, t: usize) -> Option<&Tokens> {
        Self::kept(&self.tokens, t)
    }

    fn kept(tokens: &[(usize, Tokens)], t: usize) -> Option<&Tokens> {
        tokens
            .binary_search_by_key(&t, |e| e.0)
            .ok()
            .map(|i| &tokens[i].1)
    }

    /// Frames whose tokens are kept (see [`PointTracker::tokens`]).
    pub fn kept_tokens(&self) -> usize {
        self.tokens.len()
    }

    /// Frame `t`'s points, one per query ([`TrackPoint::PENDING`] for queries whose query
    /// frame has not arrived yet); `None` if `t` has not been pushed or its points were
    /// dropped ([`TrackerOptions::history`]).
    pub fn frame(&self, t: usize) -> Option<&[TrackPoint]> {
        if t < self.base || t >= self.frames {
            return None;
        }
        let r = t - self.base;
        Some(&self.points[r * self.n..(r + 1) * self.n])
    }

    /// First frame whose points are kept: 0 unless [`TrackerOptions::history`] dropped some.
    pub fn first_kept_frame(&self) -> usize {
        self.base
    }

    /// Changes [`TrackerOptions::history`] from the next pushed frame on (frames already
    /// dropped stay dropped).
    pub fn set_history(&mut self, history: Option<usize>) {
        self.opts.history = history;
    }

    /// Decoder runs needed to track `queries` through `frames` frames.
    pub fn pairs_needed(queries: &[Query], frames: usize) -> usize {
        let mut qf: Vec<usize> = queries.iter().map(|q| q.t).collect();
        qf.sort_unstable();
        qf.dedup();
        qf.iter().filter(|&&t| t < frames).count() * frames.saturating_sub(1)
    }

    fn check_frame<C: Deref<Target = [u8]>>(&self, frame: &Frame<C>) -> Result<()> {
        if frame.dimensions() != self.frame_size {
            return Err(Error::Invalid(format!(
                "frame {} is {}x{}, the tracker was set up for {}x{} frames",
                self.frames,
                frame.width(),
                frame.height(),
                self.frame_size.0,
                self.frame_size.1
            )));
        }
        Ok(())
    }

    /// Adds frame `t = num_frames()` and tracks into it; returns `t`. When `t` is some queries'
    /// query frame, those are also tracked back through frames `0..t`.
    pub fn push_frame<C: Deref<Target = [u8]> + Sync>(
        &mut self,
        frame: &Frame<C>,
    ) -> Result<usize> {
        self.push_frames(std::slice::from_ref(frame))?;
        Ok(self.frames - 1)
    }

    /// Adds several frames at once (encoded in parallel) and tracks into them. Frames may be
    /// owned ([`image::RgbImage`]) or borrowed ([`FrameView`](super::net::FrameView)).
    pub fn push_frames<C: Deref<Target = [u8]> + Sync>(
        &mut self,
        frames: &[Frame<C>],
    ) -> Result<()> {
        for f in frames {
            self.check_frame(f)?;
        }
        let first = self.frames;
        let net = &*self.net;
        for chunk in frames.chunks(self.sessions.len()) {
            let encoded = parallel(&mut self.sessions, chunk, |s, f| net.encode_in(s, f));
            for tok in encoded {
                self.tokens.push((self.frames, tok?));
                self.frames += 1;
            }
        }
        let last = self.frames;
        self.points
            .resize((last - self.base) * self.n, TrackPoint::PENDING);
        // The work: old query frames into the new frames; new query frames into every frame.
        let mut work = Vec::new();
        for (g, group) in self.groups.iter().enumerate() {
            if group.frame < first {
                work.extend((first..last).map(|t| (g, t)));
            } else if group.frame < last {
                work.extend((0..last).filter(|&t| t != group.frame).map(|t| (g, t)));
            }
        }
        for t in first..last {
            for group in self.groups.iter().filter(|g| g.frame == t) {
                for (&i, &(x, y)) in group.rows.iter().zip(&group.orig) {
                    self.points[(t - self.base) * self.n + i] = TrackPoint {
                        x,
                        y,
                        visible: true,
                        score: 1.0,
                        xyz: [f32::NAN; 3],
                    };
                }
            }
        }
        self.run_pairs(&work)?;
        // Once every query frame has arrived, no pair will read another frame's tokens again,
        // nor write into a frame older than the newest.
        if self.groups.iter().all(|g| g.frame < last) {
            let groups = &self.groups;
            self.tokens
                .retain(|(t, _)| groups.binary_search_by_key(t, |g| g.frame).is_ok());
            if let Some(k) = self.opts.history {
                let k = k.max(1);
                if last - self.base >= 2 * k {
                    let drop = last - k - self.base;
                    self.points.drain(..drop * self.n);
                    self.base += drop;
                }
            }
        }
        Ok(())
    }

    fn run_pairs(&mut self, work: &[(usize, usize)]) -> Result<()> {
        let net = &*self.net;
        let three_d = self.opts.three_d;
        let tokens = &self.tokens[..];
        let qframes: Vec<usize> = self.groups.iter().map(|g| g.frame).collect();
        let qframes = &qframes;
        for chunk in work.chunks(self.sessions.len()) {
            let outs = parallel(&mut self.sessions, chunk, |s, &(g, t)| {
                let q = qframes[g];
                let kept = |k: usize| {
                    Self::kept(tokens, k).ok_or_else(|| {
                        Error::Invalid(format!("internal: frame {k}'s tokens were dropped"))
                    })
                };
                let (tq, tt) = (kept(q)?, kept(t)?);
                let out = net.decode_in(s, tq, tt)?;
                let pm = if three_d {
                    Some(net.pointmap_in(s, tq, tt, &out)?)
                } else {
                    None
                };
                Ok((out, pm))
            });
            for (&(g, t), res) in chunk.iter().zip(outs) {
                let (out, pm) = res?;
                let q = self.groups[g].frame;
                Self::match_into(
                    &mut self.pm,
                    &mut self.groups[g],
                    Rows {
                        points: &mut self.points,
                        base: self.base,
                        scratch: &mut self.scratch,
                    },
                    self.n,
                    q,
                    t,
                    &out,
                    pm.as_ref(),
                )?;
                if let Some(f) = self.on_pair.as_mut() {
                    f();
                }
            }
        }
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn match_into(
        pm: &mut PairMatcher,
        group: &mut Group,
        rows: Rows<'_>,
        n: usize,
        q: usize,
        t: usize,
        out: &PairOutputs,
        pmo: Option<&PointmapOutputs>,
    ) -> Result<()> {
        debug_assert_ne!(q, t);
        let Rows {
            points,
            base,
            scratch,
        } = rows;
        if t < base {
            return Err(Error::Invalid(format!(
                "frame {t}'s points were dropped (history); frames {base}.. are kept"
            )));
        }
        let t = t - base;
        // Split the track buffer into the target frame's row and the query frame's row (a
        // scratch row when the query frame's points were dropped).
        let (row, query_row) = if q < base {
            (&mut points[t * n..(t + 1) * n], scratch)
        } else if t < q - base {
            let q = q - base;
            let (a, b) = points.split_at_mut(q * n);
            (&mut a[t * n..(t + 1) * n], &mut b[..n])
        } else {
            let q = q - base;
            let (a, b) = points.split_at_mut(t * n);
            (&mut b[..n], &mut a[q * n..(q + 1) * n])
        };
        pm.run(group, out, pmo, row, query_row)
    }

    /// The per-pair hot path on its own: matches the queries of query frame `query_frame` with
    /// the decoder outputs of pair (`query_frame`, `target`) (and the pointmap outputs when 3D
    /// is on) and writes frame `target`'s points. After the first call it allocates nothing.
    /// [`PointTracker::push_frame`] calls this after decoding each pair.
    pub fn match_pair(
        &mut self,
        query_frame: usize,
        target: usize,
        out: &PairOutputs,
        pointmap: Option<&PointmapOutputs>,
    ) -> Result<()> {
        let frames = self.frames;
        if query_frame == target || query_frame >= frames || target >= frames {
            return Err(Error::Invalid(format!(
                "pair ({query_frame}, {target}) is not two distinct frames of the {frames} pushed"
            )));
        }
        let g = self
            .groups
            .iter()
            .position(|g| g.frame == query_frame)
            .ok_or_else(|| Error::Invalid(format!("no query starts at frame {query_frame}")))?;
        Self::match_into(
            &mut self.pm,
            &mut self.groups[g],
            Rows {
                points: &mut self.points,
                base: self.base,
                scratch: &mut self.scratch,
            },
            self.n,
            query_frame,
            target,
            out,
            pointmap,
        )
    }

    /// All tracks so far; an error if some query's frame never arrived, or if frames were
    /// dropped ([`TrackerOptions::history`]).
    pub fn tracks(&self) -> Result<Tracks> {
        if let Some(g) = self.groups.iter().find(|g| g.frame >= self.frames) {
            return Err(Error::Invalid(format!(
                "query {} starts at frame {}, but only {} frames were given",
                g.rows[0], g.frame, self.frames
            )));
        }
        if self.base > 0 {
            return Err(Error::Invalid(format!(
                "the points of frames 0..{} were dropped (history {:?}): read frame(t) while \
                 streaming, or keep every frame (history None)",
                self.base, self.opts.history
            )));
        }
        Ok(Tracks {
            n: self.n,
            frames: self.frames,
            points: self.points.clone(),
        })
    }
}

/// The track buffer as [`PointTracker::match_into`] writes it.
struct Rows<'a> {
    points: &'a mut [TrackPoint],
    base: usize,
    scratch: &'a mut [TrackPoint],
}

/// Runs `f` on each item of `items` (at most `sessions.len()`), one worker thread per item
/// beyond the first, each with its own session; results in item order.
fn parallel<I: Sync, R: Send>(
    sessions: &mut [Session],
    items: &[I],
    f: impl Fn(&mut Session, &I) -> Result<R> + Sync,
) -> Vec<Result<R>> {
    debug_assert!(items.len() <= sessions.len());
    if items.len() == 1 {
        return vec![f(&mut sessions[0], &items[0])];
    }
    std::thread::scope(|scope| {
        let f = &f;
        let handles: Vec<_> = sessions
            .iter_mut()
            .zip(items)
            .map(|(s, item)| scope.spawn(move || f(s, item)))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::Invalid("a tracker worker panicked".into())))
            })
            .collect()
    })
}

/// Finished tracks: `[frames, queries]` points.
#[derive(Clone, Debug)]
pub struct Tracks {
    n: usize,
    frames: usize,
    points: Vec<TrackPoint>,
}

impl Tracks {
    pub fn num_queries(&self) -> usize {
        self.n
    }
    pub fn num_frames(&self) -> usize {
        self.frames
    }
    /// Query `i` in frame `t`.
    pub fn get(&self, i: usize, t: usize) -> TrackPoint {
        self.points[t * self.n + i]
    }
    /// As the evaluation's prediction (tracks `[n, T, 2]`, occluded `[n, T]`).
    pub fn to_prediction(&self) -> Prediction {
        let mut tracks = Array3::<f32>::zeros((self.n, self.frames, 2));
        let mut occluded = Array2::from_elem((self.n, self.frames), false);
        for t in 0..self.frames {
            for i in 0..self.n {
                let p = self.get(i, t);
                tracks[[i, t, 0]] = p.x;
                tracks[[i, t, 1]] = p.y;
                occluded[[i, t]] = !p.visible;
            }
        }
        Prediction { tracks, occluded }
    }
}

/// The tracker as an [`eval::Tracker`](crate::eval::Tracker): one [`PointTracker`] per video.
pub struct ModelTracker {
    net: Arc<Network>,
    opts: TrackerOptions,
    on_pair: Option<Arc<dyn Fn() + Send + Sync>>,
}

impl ModelTracker {
    /// A tracker on `net` with default options.
    pub fn new(net: Network) -> Self {
        Self::with_options(net, TrackerOptions::default())
    }

    /// A tracker on `net`.
    pub fn with_options(net: Network, opts: TrackerOptions) -> Self {
        ModelTracker {
            net: Arc::new(net),
            opts,
            on_pair: None,
        }
    }

    /// Loads what `opts` needs from a bundle.
    pub fn load(bundle: &super::Bundle, opts: TrackerOptions) -> Result<Self> {
        Ok(Self::with_options(
            Network::load_with(bundle, opts.load_options())?,
            opts,
        ))
    }

    /// Calls `f` after every decoded pair (progress bars).
    pub fn on_pair(&mut self, f: impl Fn() + Send + Sync + 'static) {
        self.on_pair = Some(Arc::new(f));
    }

    /// The network.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// The network, shared (for a [`PointTracker`] of one's own on the same weights).
    pub fn network_arc(&self) -> Arc<Network> {
        self.net.clone()
    }

    /// The options every video is tracked with.
    pub fn options(&self) -> &TrackerOptions {
        &self.opts
    }

    /// Changes the options every later video is tracked with (the network stays as loaded:
    /// `three_d` needs the pointmap graph loaded).
    pub fn options_mut(&mut self) -> &mut TrackerOptions {
        &mut self.opts
    }

    /// Number of decoder runs tracking `queries` on a `frames`-frame video takes.
    pub fn pairs_needed(queries: &QuerySet, frames: usize) -> usize {
        let q: Vec<Query> = queries
            .query_points
            .outer_iter()
            .map(|r| Query {
                t: r[0].round_ties_even().max(0.0) as usize,
                x: 0.0,
                y: 0.0,
            })
            .collect();
        PointTracker::pairs_needed(&q, frames)
    }

    /// Tracks `queries` through `frames` (all of one size).
    pub fn track<C: Deref<Target = [u8]> + Sync>(
        &self,
        frames: &[Frame<C>],
        queries: &[Query],
    ) -> Result<Tracks> {
        let size = frames
            .first()
            .map(|f| f.dimensions())
            .ok_or_else(|| Error::Invalid("no frames to track in".into()))?;
        if let Some((i, q)) = queries
            .iter()
            .enumerate()
            .find(|(_, q)| q.t >= frames.len())
        {
            return Err(Error::Invalid(format!(
                "query {i} is at frame {}, the video has {}",
                q.t,
                frames.len()
            )));
        }
        let mut opts = self.opts;
        opts.frames_hint = frames.len();
        let mut pt = PointTracker::new(self.net.clone(), size, queries, opts)?;
        if let Some(f) = &self.on_pair {
            let f = f.clone();
            pt.on_pair(move || f());
        }
        pt.push_frames(frames)?;
        pt.tracks()
    }
}

impl Tracker for ModelTracker {
    fn name(&self) -> String {
        format!("model {}", self.net.bundle().manifest().name)
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        let source = std::path::Path::new(&video.name);
        let frames = (0..video.num_frames())
            .map(|t| video.frames.get(t, source))
            .collect::<Result<Vec<_>>>()?;
        let mut q = Vec::with_capacity(queries.len());
        for (i, r) in queries.query_points.outer_iter().enumerate() {
            let t = r[0];
            if !(t.is_finite() && t >= 0.0) {
                return Err(Error::Invalid(format!("query {i} has frame index {t}")));
            }
            q.push(Query {
                t: t.round_ties_even() as usize,
                x: r[2],
                y: r[1],
            });
        }
        Ok(self.track(&frames, &q)?.to_prediction())
    }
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
