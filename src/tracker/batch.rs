//! [`ModelTracker`]: a network and options that track whole videos (batch), one
//! [`PointTracker`] per video.

use std::ops::Deref;
use std::sync::Arc;

use super::{PointTracker, TrackerOptions};
use crate::error::{Error, Result};
use crate::io::tracks::{Query, Tracks};
use crate::metrics::QuerySet;
use crate::runtime::{Bundle, Frame, Network};

/// Whole videos through one network, one [`PointTracker`] per video (the evaluation drives it
/// through `eval::Tracker`, implemented beside the evaluation in `eval/model.rs`).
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
    pub fn load(bundle: &Bundle, opts: TrackerOptions) -> Result<Self> {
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
