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
//! however long the stream (`examples/soak.rs` measures). With the Viterbi decoder and
//! [`TrackerOptions::lag`] = `Some(L)` a frame's points are final `L` frames after it arrives
//! (fixed-lag smoothing; the newer frames hold the provisional argmax).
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
//! use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};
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

mod batch;
pub mod decode;
mod options;
mod pair;
mod queries;

use std::ops::Deref;
use std::sync::Arc;

pub use self::batch::ModelTracker;
use self::decode::{
    viterbi_chain, Candidate, ChainScratch, LagChains, PeakSearch, REFERENCE_WIDTH,
};
pub use self::decode::{Decode, ViterbiParams};
pub use self::options::{PixelConvention, TrackerOptions};
use self::pair::{Group, PairMatcher, Rows};
use crate::error::{Error, Result};
pub use crate::io::tracks::{Query, TrackPoint, Tracks};
use crate::matcher::{Matcher, BLOCK, MAP_BAND};
use crate::runtime::{Frame, Network, PairOutputs, PointmapOutputs, Session, Tokens};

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
    /// `[frames - cbase, n, k]`: each query's candidates per frame for the Viterbi decoder
    /// (empty for the argmax).
    cands: Vec<Candidate>,
    /// First frame whose candidates are kept: `base` offline; with a lag, once every query
    /// frame has arrived, only the frames the lag (and the lookback) can still read
    /// ([`PointTracker::prune_candidates`]), so candidate memory stays bounded by `L` and `k`
    /// even when every frame's points are kept.
    cbase: usize,
    sessions: Vec<Session>,
    pm: PairMatcher,
    /// Fixed-lag state of the forward chains ([`TrackerOptions::lag`]).
    lag: Option<LagChains>,
    /// Per slot (a column of the track buffer): the query tracked in it, `None` once removed
    /// ([`PointTracker::remove_queries`]).
    live: Vec<Option<Query>>,
    /// Per slot: the first frame its query was tracked in (0 for queries given up front; the
    /// oldest frame an added query was tracked back to).
    since: Vec<usize>,
    /// Removed slots, ascending: [`PointTracker::add_queries`] reuses them first.
    free: Vec<usize>,
    on_pair: Option<Box<dyn FnMut() + Send>>,
}

/// Where query point `q` lies in the network's maps (`input`: its size; `frame`: the original
/// frame's): its network coordinates and the flat index of its (clamped, truncated) pixel. The
/// error says what is wrong with the point.
fn place(
    q: &Query,
    frame: (u32, u32),
    input: (u32, u32),
    shift: f64,
) -> std::result::Result<((f32, f32), usize), String> {
    let (fw, fh) = frame;
    if !(q.x.is_finite() && q.y.is_finite()) {
        return Err("is not finite".into());
    }
    if q.x < 0.0 || q.y < 0.0 || q.x > fw as f32 || q.y > fh as f32 {
        return Err(format!("is outside the {fw}x{fh} frame"));
    }
    let (wi, hi) = (input.0 as usize, input.1 as usize);
    let (sx, sy) = (
        f64::from(input.0) / f64::from(fw),
        f64::from(input.1) / f64::from(fh),
    );
    let x = (f64::from(q.x) * sx - shift) as f32;
    let y = (f64::from(q.y) * sy - shift) as f32;
    let px = x.clamp(0.0, (wi - 1) as f32).floor() as usize;
    let py = y.clamp(0.0, (hi - 1) as f32).floor() as usize;
    Ok(((x, y), py * wi + px))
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
        if let Decode::Viterbi(p) = &opts.decode {
            p.validate().map_err(Error::Invalid)?;
            match (opts.lag, opts.history) {
                (None, Some(_)) => {
                    return Err(Error::Invalid(
                        "the offline Viterbi decoder needs every frame's candidates (history \
                         None); for a bounded history stream with a lag (TrackerOptions::lag)"
                            .into(),
                    ))
                }
                (Some(l), Some(h)) if h.max(1) <= l => {
                    return Err(Error::Invalid(format!(
                        "history {h} keeps too few frames for lag {l}: keep more than the lag"
                    )))
                }
                _ => {}
            }
        } else if opts.lag.is_some() {
            return Err(Error::Invalid(
                "a lag applies to the Viterbi decoder (Decode::Viterbi) only".into(),
            ));
        }
        let kk = opts.decode.candidates();
        let viterbi = matches!(opts.decode, Decode::Viterbi(_));
        let (w, h) = net.input_size();
        let (wi, hi) = (w as usize, h as usize);
        let (sx, sy) = (f64::from(w) / f64::from(fw), f64::from(h) / f64::from(fh));
        let shift = match opts.convention {
            PixelConvention::Raster => 0.5,
            PixelConvention::PointSt3R => 0.0,
        };
        let mut groups: Vec<Group> = Vec::new();
        for (i, q) in queries.iter().enumerate() {
            let (xy, pixel) = place(q, frame_size, (w, h), shift).map_err(|why| {
                Error::Invalid(format!("query {i} (t {}, x {}, y {}) {why}", q.t, q.x, q.y))
            })?;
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
            g.net_xy.push(xy);
            g.pixel.push(pixel);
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
            k: kk,
            viterbi,
            stay: matches!(opts.decode, Decode::Viterbi(p) if p.stay),
            maps: if viterbi {
                vec![0.0; BLOCK * wi * hi]
            } else {
                Vec::new()
            },
            cols: if viterbi {
                vec![0.0; BLOCK * hi.div_ceil(MAP_BAND) * wi]
            } else {
                Vec::new()
            },
            peaks: Vec::with_capacity(kk),
            search: if viterbi {
                PeakSearch::new(wi, hi)
            } else {
                PeakSearch::default()
            },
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
            cands: if viterbi {
                // With a lag only the newest few frames' candidates stay (plus a push's worth).
                let frames = match opts.lag {
                    Some(l) => opts
                        .frames_hint
                        .min(l + 2 + opts.lookback.unwrap_or(0) + opts.threads.max(1)),
                    None => opts.frames_hint,
                };
                Vec::with_capacity(frames * n * kk)
            } else {
                Vec::new()
            },
            cbase: 0,
            sessions,
            lag: match (opts.lag, viterbi) {
                (Some(l), true) => Some(LagChains::new(n, kk, l)),
                _ => None,
            },
            pm,
            live: queries.iter().copied().map(Some).collect(),
            since: vec![0; n],
            free: Vec::new(),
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
        if self.pm.viterbi {
            self.cands
                .resize((last - self.cbase) * self.n * self.pm.k, Candidate::NONE);
        }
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
        if self.lag.is_some() {
            self.advance_lag(first, last);
        }
        // Once every query frame has arrived, no pair will read another frame's tokens again
        // (but those a query added later may: TrackerOptions::lookback), nor write into a frame
        // older than the newest.
        if self.prune_tokens() {
            if let Some(k) = self.opts.history {
                let k = k.max(1);
                if last - self.base >= 2 * k {
                    let drop = last - k - self.base;
                    self.points.drain(..drop * self.n);
                    self.base += drop;
                }
            }
            self.prune_candidates();
        }
        Ok(())
    }

    /// Drops the candidates no decoding step will read again (once every query frame has
    /// arrived): frames before `base` (their points are gone), and with a lag `L` every frame
    /// before the newest `max(L, lookback + 1) + 1`: the forward chains read only the frames
    /// from `L` behind the newest on, a stream's end backtracks through the last `L`, and a
    /// query added at the newest frame writes the lookback's frames. The offline decoder
    /// keeps every frame's.
    fn prune_candidates(&mut self) {
        if !self.pm.viterbi {
            return;
        }
        let keep_from = match self.lag {
            Some(ref lag) => {
                let keep = lag.lag().max(self.opts.lookback.map_or(0, |l| l + 1)) + 1;
                self.frames.saturating_sub(keep).max(self.base)
            }
            None => self.base,
        };
        if keep_from > self.cbase {
            self.cands
                .drain(..(keep_from - self.cbase) * self.n * self.pm.k);
            self.cbase = keep_from;
        }
    }

    /// First frame whose Viterbi candidates are kept (0 offline; with a lag the newest few
    /// frames' only, once every query frame has arrived).
    pub fn first_kept_candidates(&self) -> usize {
        self.cbase
    }

    /// Once every query frame has arrived, drops the tokens no pair will read again: all but
    /// the query frames' and the newest `lookback + 1` frames'. Returns whether every query
    /// frame has arrived.
    fn prune_tokens(&mut self) -> bool {
        let last = self.frames;
        if !self.groups.iter().all(|g| g.frame < last) {
            return false;
        }
        let from = self
            .opts
            .lookback
            .map_or(usize::MAX, |l| last.saturating_sub(l + 1));
        let groups = &self.groups;
        self.tokens
            .retain(|(t, _)| *t >= from || groups.binary_search_by_key(t, |g| g.frame).is_ok());
        true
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
                        cands: &mut self.cands,
                        base: self.base,
                        cbase: self.cbase,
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
            cands,
            base,
            cbase,
            scratch,
        } = rows;
        if t < base {
            return Err(Error::Invalid(format!(
                "frame {t}'s points were dropped (history); frames {base}.. are kept"
            )));
        }
        if pm.viterbi && t < cbase {
            return Err(Error::Invalid(format!(
                "frame {t}'s Viterbi candidates were dropped (a lag keeps the newest frames'); \
                 frames {cbase}.. are kept"
            )));
        }
        let tc = t - cbase;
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
        let kk = pm.k;
        let cands: &mut [Candidate] = if pm.viterbi {
            &mut cands[tc * n * kk..(tc + 1) * n * kk]
        } else {
            &mut []
        };
        pm.run(group, out, pmo, row, query_row, cands)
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
                cands: &mut self.cands,
                base: self.base,
                cbase: self.cbase,
                scratch: &mut self.scratch,
            },
            self.n,
            query_frame,
            target,
            out,
            pointmap,
        )
    }

    /// The options this tracker was made with.
    pub fn options(&self) -> &TrackerOptions {
        &self.opts
    }

    /// All tracks so far; an error if some query's frame never arrived, or if frames were
    /// dropped ([`TrackerOptions::history`]).
    pub fn tracks(&self) -> Result<Tracks> {
        if let (Some(lag), Decode::Viterbi(_)) = (&self.lag, &self.opts.decode) {
            return self.tracks_lagged(lag);
        }
        self.tracks_decoded(&self.opts.decode)
    }

    /// Every query's frame has arrived and no frame's points were dropped.
    fn check_complete(&self) -> Result<()> {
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
        Ok(())
    }

    /// The tracker keeps at least `p.k` candidates per query and frame, of every frame.
    fn check_candidates(&self, p: &ViterbiParams) -> Result<()> {
        if self.cbase > 0 {
            return Err(Error::Invalid(format!(
                "the Viterbi candidates of frames 0..{} were dropped (a lag keeps only the \
                 newest frames'): decode again from a tracker without a lag",
                self.cbase
            )));
        }
        if !self.pm.viterbi || p.k > self.pm.k {
            return Err(Error::Invalid(format!(
                "Viterbi decoding with {} candidates needs a tracker set up to keep at least \
                 that many (Decode::Viterbi, k >= {}); this one keeps {}",
                p.k,
                p.k,
                if self.pm.viterbi { self.pm.k } else { 0 }
            )));
        }
        // The query's own position is a candidate made while tracking (in the last slot when
        // the peaks fill them): decoding cannot add it, drop it, or read fewer slots with it.
        if p.stay != self.pm.stay || (p.stay && p.k != self.pm.k) {
            return Err(Error::Invalid(format!(
                "Viterbi decoding with stay {} and {} candidates: this tracker made its \
                 candidates with stay {} and {} (set up the tracker with the stay you decode with, \
                 and with stay the same k)",
                p.stay, p.k, self.pm.stay, self.pm.k
            )));
        }
        Ok(())
    }

    /// [`PointTracker::tracks`] with fixed-lag smoothing: the points as streamed, the frames
    /// not final yet (the last `lag` of each forward chain) decoded by a backtrack from the
    /// last frame, as the stream's end allows.
    fn tracks_lagged(&self, lag: &LagChains) -> Result<Tracks> {
        self.check_complete()?;
        let mut points = self.points.clone();
        let layout = Layout {
            n: self.n,
            stride: self.pm.k,
            base: 0,
            cbase: self.cbase,
        };
        lag_tail(lag, &self.groups, &self.cands, &mut points, layout);
        Ok(Tracks::from_points(self.n, self.frames, points))
    }

    /// Fixed-lag smoothing after frames `first..last` were matched ([`lag_frames`]).
    fn advance_lag(&mut self, first: usize, last: usize) {
        let (Some(mut lag), Decode::Viterbi(p)) = (self.lag.take(), self.opts.decode) else {
            return;
        };
        let scale = REFERENCE_WIDTH / self.frame_size.0 as f32;
        lag_frames(
            &mut lag,
            &self.groups,
            &self.since,
            &self.cands,
            &mut self.points,
            Layout {
                n: self.n,
                stride: self.pm.k,
                base: self.base,
                cbase: self.cbase,
            },
            (first, last),
            &p,
            scale,
        );
        self.lag = Some(lag);
    }

    /// The tracks a stream decoded with `p` and fixed lag `lag` would end with (as
    /// [`TrackerOptions::lag`] gives them), from the candidates this tracker kept: the
    /// network does not run again (the tracker keeps every frame and at least `p.k`
    /// candidates, as for [`PointTracker::tracks_decoded`]).
    pub fn tracks_decoded_lag(&self, p: &ViterbiParams, lag: usize) -> Result<Tracks> {
        p.validate().map_err(Error::Invalid)?;
        self.check_candidates(p)?;
        self.check_complete()?;
        let layout = Layout {
            n: self.n,
            stride: self.pm.k,
            base: 0,
            cbase: self.cbase,
        };
        // Provisional points: each frame's best candidate (the argmax), as a stream has them
        // before smoothing (whatever this tracker's own decoding wrote).
        let mut points = self.points.clone();
        for g in &self.groups {
            for &i in &g.rows {
                for t in (0..self.frames).filter(|&t| t != g.frame) {
                    let c = &self.cands[layout.cands(t, i)];
                    if !c.is_none() {
                        set_pick(&mut points[layout.point(t, i)], c);
                    }
                }
            }
        }
        let mut chains = LagChains::new(self.n, p.k, lag);
        let scale = REFERENCE_WIDTH / self.frame_size.0 as f32;
        // Frames arrive one at a time, as a stream's.
        for t in 0..self.frames {
            lag_frames(
                &mut chains,
                &self.groups,
                &self.since,
                &self.cands,
                &mut points,
                layout,
                (t, t + 1),
                p,
                scale,
            );
        }
        lag_tail(&chains, &self.groups, &self.cands, &mut points, layout);
        Ok(Tracks::from_points(self.n, self.frames, points))
    }

    /// All tracks so far, decoded with `decode` instead of the tracker's own: the argmax, or
    /// the Viterbi decoder with other parameters (the tracker must keep candidates, set up with
    /// [`Decode::Viterbi`], and at least as many per frame). The network does not run again.
    pub fn tracks_decoded(&self, decode: &Decode) -> Result<Tracks> {
        self.check_complete()?;
        let mut points = self.points.clone();
        if let Decode::Viterbi(p) = decode {
            p.validate().map_err(Error::Invalid)?;
            self.check_candidates(p)?;
            self.decode_viterbi(p, &mut points);
        }
        Ok(Tracks::from_points(self.n, self.frames, points))
    }

    /// Replaces every query's per-frame argmax with the Viterbi path through its candidates,
    /// forward and backward from its query frame (visibility stays the head's call).
    fn decode_viterbi(&self, p: &ViterbiParams, points: &mut [TrackPoint]) {
        let mut scratch = ChainScratch::default();
        for g in &self.groups {
            for (&i, &start) in g.rows.iter().zip(&g.orig) {
                self.viterbi_query(g.frame, i, start, self.frames, p, points, &mut scratch);
            }
        }
    }

    /// [`PointTracker::decode_viterbi`] for the query in slot `i` (query frame `q`, point
    /// `start`), over the frames it was tracked in before frame `end`.
    #[allow(clippy::too_many_arguments)]
    fn viterbi_query(
        &self,
        q: usize,
        i: usize,
        start: (f32, f32),
        end: usize,
        p: &ViterbiParams,
        points: &mut [TrackPoint],
        scratch: &mut ChainScratch,
    ) {
        let at = Layout {
            n: self.n,
            stride: self.pm.k,
            base: self.base,
            cbase: self.cbase,
        };
        let scale = REFERENCE_WIDTH / self.frame_size.0 as f32;
        let forward: Vec<usize> = ((q + 1).max(self.base)..end).collect();
        chain_into(
            &self.cands,
            points,
            at,
            (i, start),
            &forward,
            p,
            scale,
            scratch,
        );
        let lo = self.since[i].max(self.base);
        let backward: Vec<usize> = (lo..q).rev().collect();
        chain_into(
            &self.cands,
            points,
            at,
            (i, start),
            &backward,
            p,
            scale,
            scratch,
        );
    }
}

/// Where a query's points and candidates lie in the track buffers: `n` queries, `stride`
/// candidates kept per query and frame, points of frames from `base` on, candidates of frames
/// from `cbase` on.
#[derive(Clone, Copy)]
struct Layout {
    n: usize,
    stride: usize,
    base: usize,
    cbase: usize,
}

impl Layout {
    fn point(&self, t: usize, i: usize) -> usize {
        (t - self.base) * self.n + i
    }

    fn cands(&self, t: usize, i: usize) -> usize {
        ((t - self.cbase) * self.n + i) * self.stride
    }
}

fn set_pick(pt: &mut TrackPoint, c: &Candidate) {
    pt.x = c.x;
    pt.y = c.y;
    pt.score = c.score;
    pt.xyz = c.xyz;
}

/// Fixed-lag smoothing after frames `first..last` were matched: each forward chain takes the
/// new frames in order and finalises the frame `lag` behind; queries whose query frame is
/// among the new frames get their frames before it from the offline backward chain (those
/// frames are all there).
#[allow(clippy::too_many_arguments)]
fn lag_frames(
    lag: &mut LagChains,
    groups: &[Group],
    since: &[usize],
    cands: &[Candidate],
    points: &mut [TrackPoint],
    at: Layout,
    (first, last): (usize, usize),
    p: &ViterbiParams,
    scale: f32,
) {
    let l = lag.lag();
    let k = p.k;
    for g in groups {
        let q = g.frame;
        if q >= last {
            continue;
        }
        if q >= first && q > at.base {
            for (&i, &start) in g.rows.iter().zip(&g.orig) {
                backward_chain(cands, points, at, (q, i, start), since[i], p, scale);
            }
        }
        for (&i, &start) in g.rows.iter().zip(&g.orig) {
            for t in first.max(q + 1)..last {
                let prev = (t > q + 1).then(|| {
                    (
                        &cands[at.cands(t - 1, i)..at.cands(t - 1, i) + k],
                        points[at.point(t - 1, i)].visible,
                    )
                });
                let cur = &cands[at.cands(t, i)..at.cands(t, i) + k];
                let visible = points[at.point(t, i)].visible;
                let c = lag.push(i, start, prev, cur, visible, p, scale);
                if c >= l {
                    let j = lag.oldest_pick(i, l + 1);
                    let f = t - l;
                    set_pick(&mut points[at.point(f, i)], &cands[at.cands(f, i) + j]);
                }
            }
        }
    }
}

/// The offline backward chain of the query in slot `i` (query frame `q`, point `start`) from
/// frame `q - 1` down to frame `since` (or the oldest kept), written into `points`.
fn backward_chain(
    cands: &[Candidate],
    points: &mut [TrackPoint],
    at: Layout,
    (q, i, start): (usize, usize, (f32, f32)),
    since: usize,
    p: &ViterbiParams,
    scale: f32,
) {
    let ts: Vec<usize> = (since.max(at.base)..q).rev().collect();
    let mut scratch = ChainScratch::default();
    chain_into(cands, points, at, (i, start), &ts, p, scale, &mut scratch);
}

/// The Viterbi path of the query in slot `i` (point `start`) along frames `ts` (outward from
/// its query frame), written into `points`.
#[allow(clippy::too_many_arguments)]
fn chain_into(
    cands: &[Candidate],
    points: &mut [TrackPoint],
    at: Layout,
    (i, start): (usize, (f32, f32)),
    ts: &[usize],
    p: &ViterbiParams,
    scale: f32,
    scratch: &mut ChainScratch,
) {
    let chain: Vec<&[Candidate]> = ts
        .iter()
        .map(|&t| &cands[at.cands(t, i)..at.cands(t, i) + p.k])
        .collect();
    let visible: Vec<bool> = ts.iter().map(|&t| points[at.point(t, i)].visible).collect();
    let mut pick = vec![0usize; ts.len()];
    viterbi_chain(start, &chain, &visible, p, scale, scratch, &mut pick);
    for (&t, &j) in ts.iter().zip(&pick) {
        set_pick(&mut points[at.point(t, i)], &cands[at.cands(t, i) + j]);
    }
}

/// The end of a stream: each forward chain's frames not final yet (its last `lag`) from a
/// backtrack from its last frame.
fn lag_tail(
    lag: &LagChains,
    groups: &[Group],
    cands: &[Candidate],
    points: &mut [TrackPoint],
    at: Layout,
) {
    for g in groups {
        for &i in &g.rows {
            lag_tail_query(lag, g.frame, i, cands, points, at);
        }
    }
}

/// [`lag_tail`] for the query in slot `i` (query frame `q`).
fn lag_tail_query(
    lag: &LagChains,
    q: usize,
    i: usize,
    cands: &[Candidate],
    points: &mut [TrackPoint],
    at: Layout,
) {
    let mut picks = vec![0usize; lag.lag() + 1];
    let len = lag.len(i);
    let count = len.min(lag.lag());
    lag.backtrack(i, count, &mut picks);
    for (m, &j) in picks[..count].iter().enumerate() {
        let t = q + 1 + len - count + m;
        // (A history shortened below the lag by set_history may have dropped it.)
        if t >= at.base && t >= at.cbase {
            set_pick(&mut points[at.point(t, i)], &cands[at.cands(t, i) + j]);
        }
    }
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
