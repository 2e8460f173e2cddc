//! Queries that come and go while streaming: [`PointTracker::add_queries`] starts points at the
//! newest frame (tracked back through the frames [`TrackerOptions::lookback`] keeps, and
//! forward as frames arrive) and [`PointTracker::remove_queries`] stops them, freeing their
//! slot of the track buffer for the next query added.
//!
//! A query lives in a *slot*, a column of the track buffer: [`PointTracker::frame`] returns one
//! point per slot and [`PointTracker::query`] says which query a slot holds. The queries given
//! to [`PointTracker::new`] hold slots `0..n` in their order; an added query takes the lowest
//! free slot, or a new one at the end. Its points are computed exactly as batch tracking with
//! the same query would compute them, over the frames it was tracked in.

use super::decode::{Candidate, ChainScratch, Decode, REFERENCE_WIDTH};
use super::options::PixelConvention;
use super::pair::Group;
use super::{backward_chain, lag_tail_query, place, Layout, PointTracker};
use crate::error::{Error, Result};
use crate::io::tracks::{Query, TrackPoint};

impl PointTracker {
    /// Adds queries at points `(x, y)` (raster pixels of the original frame) of the newest
    /// frame `t = num_frames() - 1` (of frame 0 before any frame is pushed: they are then
    /// queries of frame 0, as if given up front). Each is tracked back through the up to
    /// [`TrackerOptions::lookback`](super::TrackerOptions::lookback) frames before `t` whose
    /// points are kept, at once, and forward into every frame pushed from now on. Returns the
    /// slot of each (its index in [`PointTracker::frame`]'s rows), reusing removed queries'
    /// slots first; a reused slot's older points are cleared. Refused (nothing changes) when a
    /// point is not finite or outside the frame, or when the newest frame's tokens are gone
    /// (set `lookback`).
    pub fn add_queries(&mut self, points: &[(f32, f32)]) -> Result<Vec<usize>> {
        let q = self.frames.saturating_sub(1);
        let shift = match self.opts.convention {
            PixelConvention::Raster => 0.5,
            PixelConvention::PointSt3R => 0.0,
        };
        let input = self.net.input_size();
        let mut group = Group {
            frame: q,
            rows: Vec::with_capacity(points.len()),
            orig: Vec::with_capacity(points.len()),
            net_xy: Vec::with_capacity(points.len()),
            pixel: Vec::with_capacity(points.len()),
        };
        for (j, &(x, y)) in points.iter().enumerate() {
            let query = Query { t: q, x, y };
            let (xy, pixel) = place(&query, self.frame_size, input, shift)
                .map_err(|why| Error::Invalid(format!("added query {j} (x {x}, y {y}) {why}")))?;
            group.orig.push((x, y));
            group.net_xy.push(xy);
            group.pixel.push(pixel);
        }
        if points.is_empty() {
            return Ok(Vec::new());
        }
        if self.frames > 0 && Self::kept(&self.tokens, q).is_none() {
            return Err(Error::Invalid(format!(
                "cannot add queries at frame {q}: its encoder tokens were dropped; set \
                 TrackerOptions::lookback (Some(0) or more) to add queries while streaming"
            )));
        }
        // The frames tracked back through: the lookback, within the kept points.
        let lo = match (self.frames, self.opts.lookback) {
            (0, _) | (_, None) => q,
            (_, Some(l)) => q.saturating_sub(l).max(self.base).max(self.cbase),
        };
        // Slots: the lowest free ones, then new ones at the end.
        let take = points.len().min(self.free.len());
        let mut slots: Vec<usize> = self.free.drain(..take).collect();
        let grow = points.len() - take;
        slots.extend(self.n..self.n + grow);
        self.grow_slots(grow);
        let (n, kk) = (self.n, self.pm.k);
        let rows = self.frames - self.base;
        let crows = self.frames - self.cbase;
        for (&s, &(x, y)) in slots.iter().zip(&group.orig) {
            for r in 0..rows {
                self.points[r * n + s] = TrackPoint::PENDING;
            }
            if self.pm.viterbi {
                for r in 0..crows {
                    self.cands[(r * n + s) * kk..(r * n + s + 1) * kk].fill(Candidate::NONE);
                }
            }
            if let Some(lag) = self.lag.as_mut() {
                lag.reset(s);
            }
            self.live[s] = Some(Query { t: q, x, y });
            self.since[s] = if self.frames == 0 { 0 } else { lo };
            if self.frames > 0 {
                self.points[(q - self.base) * n + s] = TrackPoint {
                    x,
                    y,
                    visible: true,
                    score: 1.0,
                    xyz: [f32::NAN; 3],
                };
            }
        }
        group.rows = slots.clone();
        // The matcher takes a whole query frame's queries at once.
        let existing = self
            .groups
            .iter()
            .find(|g| g.frame == q)
            .map_or(0, |g| g.rows.len());
        self.pm.matcher.reserve(existing + slots.len());
        if self.frames > 0 && lo < q {
            // Back through the kept frames, as a query frame arriving does.
            self.groups.push(group);
            let g = self.groups.len() - 1;
            let work: Vec<(usize, usize)> = (lo..q).map(|t| (g, t)).collect();
            let res = self.run_pairs(&work);
            group = self.groups.pop().expect("pushed above");
            if let Err(e) = res {
                // Leave no half-added query behind.
                self.release(&slots);
                return Err(e);
            }
            if let (Some(_), Decode::Viterbi(p)) = (&self.lag, &self.opts.decode) {
                let at = Layout {
                    n,
                    stride: kk,
                    base: self.base,
                    cbase: self.cbase,
                };
                let scale = REFERENCE_WIDTH / self.frame_size.0 as f32;
                for (&i, &start) in group.rows.iter().zip(&group.orig) {
                    backward_chain(
                        &self.cands,
                        &mut self.points,
                        at,
                        (q, i, start),
                        lo,
                        p,
                        scale,
                    );
                }
            }
        }
        match self.groups.iter().position(|g| g.frame == q) {
            Some(g) => {
                let g = &mut self.groups[g];
                g.rows.extend_from_slice(&group.rows);
                g.orig.extend_from_slice(&group.orig);
                g.net_xy.extend_from_slice(&group.net_xy);
                g.pixel.extend_from_slice(&group.pixel);
            }
            None => {
                let at = self.groups.partition_point(|g| g.frame < q);
                self.groups.insert(at, group);
            }
        }
        Ok(slots)
    }

    /// Stops tracking the queries in `slots`: their points so far stay readable (with the
    /// Viterbi decoder they are decoded now, over the frames seen: offline the whole path,
    /// with a lag the frames not final yet) until the slot is reused by
    /// [`PointTracker::add_queries`]; from the next frame on they are
    /// [`TrackPoint::PENDING`]. Tokens no query needs any more are dropped. Refused (nothing
    /// changes) when a slot holds no live query or is given twice.
    pub fn remove_queries(&mut self, slots: &[usize]) -> Result<()> {
        for (j, &s) in slots.iter().enumerate() {
            if s >= self.n || self.live[s].is_none() {
                return Err(Error::Invalid(format!(
                    "slot {s} holds no live query ({} slots; live: {})",
                    self.n,
                    self.live_queries()
                )));
            }
            if slots[..j].contains(&s) {
                return Err(Error::Invalid(format!("slot {s} is given twice")));
            }
        }
        for &s in slots {
            let q = self.live[s].expect("checked above");
            // Frames not pushed yet get nothing; a query whose frame has not arrived has no
            // points to decode.
            if q.t < self.frames {
                self.finalise(s, q);
            }
        }
        self.release(slots);
        self.prune_tokens();
        Ok(())
    }

    /// The query in `slot`, if one is tracked there (its query frame and point).
    pub fn query(&self, slot: usize) -> Option<Query> {
        self.live.get(slot).copied().flatten()
    }

    /// Queries being tracked (slots holding a live query).
    pub fn live_queries(&self) -> usize {
        self.live.iter().filter(|q| q.is_some()).count()
    }

    /// Changes [`TrackerOptions::lookback`](super::TrackerOptions::lookback) from now on
    /// (tokens already dropped stay dropped).
    pub fn set_lookback(&mut self, lookback: Option<usize>) {
        self.opts.lookback = lookback;
        self.prune_tokens();
    }

    /// The Viterbi decoder's final word on the query in slot `s` before it stops.
    fn finalise(&mut self, s: usize, q: Query) {
        let Decode::Viterbi(p) = self.opts.decode else {
            return;
        };
        let Some(g) = self.groups.iter().position(|g| g.frame == q.t) else {
            return;
        };
        let start = {
            let g = &self.groups[g];
            let k = g
                .rows
                .iter()
                .position(|&r| r == s)
                .expect("slot in its group");
            g.orig[k]
        };
        let at = Layout {
            n: self.n,
            stride: self.pm.k,
            base: self.base,
            cbase: self.cbase,
        };
        let mut points = std::mem::take(&mut self.points);
        match &self.lag {
            Some(lag) => lag_tail_query(lag, q.t, s, &self.cands, &mut points, at),
            None => {
                let mut scratch = ChainScratch::default();
                self.viterbi_query(q.t, s, start, self.frames, &p, &mut points, &mut scratch);
            }
        }
        self.points = points;
    }

    /// Takes the queries in `slots` out of their groups and frees the slots.
    fn release(&mut self, slots: &[usize]) {
        for &s in slots {
            for g in &mut self.groups {
                if let Some(k) = g.rows.iter().position(|&r| r == s) {
                    g.rows.remove(k);
                    g.orig.remove(k);
                    g.net_xy.remove(k);
                    g.pixel.remove(k);
                }
            }
            self.live[s] = None;
            if let Some(lag) = self.lag.as_mut() {
                lag.reset(s);
            }
            let at = self.free.partition_point(|&f| f < s);
            self.free.insert(at, s);
        }
        self.groups.retain(|g| !g.rows.is_empty());
    }

    /// `extra` more slots at the end of every kept frame's row (and candidate rows).
    fn grow_slots(&mut self, extra: usize) {
        if extra == 0 {
            return;
        }
        let (n, kk) = (self.n, self.pm.k);
        let m = n + extra;
        let rows = self.frames - self.base;
        let mut points = Vec::with_capacity(rows.max(self.opts.frames_hint) * m);
        for r in 0..rows {
            points.extend_from_slice(&self.points[r * n..(r + 1) * n]);
            points.extend(std::iter::repeat_n(TrackPoint::PENDING, extra));
        }
        self.points = points;
        if self.pm.viterbi {
            let crows = self.frames - self.cbase;
            let mut cands =
                Vec::with_capacity(crows.max(self.cands.capacity() / (n * kk).max(1)) * m * kk);
            for r in 0..crows {
                cands.extend_from_slice(&self.cands[r * n * kk..(r + 1) * n * kk]);
                cands.extend(std::iter::repeat_n(Candidate::NONE, extra * kk));
            }
            self.cands = cands;
        }
        self.scratch.resize(m, TrackPoint::PENDING);
        self.live.resize(m, None);
        self.since.resize(m, 0);
        if let Some(lag) = self.lag.as_mut() {
            lag.grow(m);
        }
        self.n = m;
    }
}
