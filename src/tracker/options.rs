//! The tracker's settings and its pixel conventions.

use super::decode::Decode;
use crate::runtime::LoadOptions;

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
    /// How the matcher's output becomes tracks: the paper's per-frame argmax, or a path
    /// through each query's candidates ([`Decode::Viterbi`]).
    pub decode: Decode,
    /// Streaming Viterbi (fixed-lag smoothing; with [`Decode::Viterbi`] only): `Some(L)` makes
    /// each frame's points final `L` frames after it arrives (`0`: as soon as it arrives; the
    /// newer frames hold the provisional argmax), with memory bounded by `L` and `k`, so it
    /// works with a bounded `history` (which must keep more than `L` frames). `None`: the
    /// offline path, decoded by [`PointTracker::tracks`](super::PointTracker::tracks) over the
    /// whole video (needs `history: None`).
    pub lag: Option<usize>,
    /// Queries added while streaming ([`PointTracker::add_queries`](super::PointTracker::add_queries)):
    /// `Some(l)` keeps the encoder tokens of the newest frame and of the `l` frames before it
    /// (196 KB a frame for the small model), so a query added at the newest frame is tracked
    /// back through up to `l` earlier frames (those whose points are still kept) and forward as
    /// frames arrive. `None` keeps only what the queries given up front need; adding a query
    /// is then refused once the newest frame's tokens are gone.
    pub lookback: Option<usize>,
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
            decode: Decode::Argmax,
            lag: None,
            lookback: None,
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
