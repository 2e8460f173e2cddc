//! TAP-Vid 2D/3D and PIPs++ metrics, identical to the reference implementations.
//!
//! * [`tapvid`]: google-deepmind/tapnet `compute_tapvid_metrics` and its query samplers
//!   `sample_queries_first` / `sample_queries_strided` (TAP-Vid DAVIS, Kinetics, RGB-Stacking,
//!   RoboTAP).
//! * [`tapvid3d`]: tapnet `tapvid3d/evaluation/metrics.py` `compute_tapvid3d_metrics` (APD,
//!   3D-AJ, OA) with its depth-scaling modes.
//! * [`pips`]: PIPs++ / PointOdyssey `d_avg`, survival and median trajectory error (aharley/pips2
//!   `test_on_pod.py`), with the EgoPoints variants (`delta*_avg`, visibility accuracy).
//!
//! # Conventions
//! All 2D coordinates are pixels in the raster convention ((0, 0) is the top-left corner of the
//! top-left pixel), **already scaled to the evaluation resolution** by the caller. tapnet evaluates
//! TAP-Vid at 256x256: its readers resize the video to 256x256 (aspect ratio ignored) and multiply
//! the normalised points by (256, 256); predictions made at another resolution `W x H` are brought
//! to that space by pure multiplication, `x * 256 / W`, `y * 256 / H` (no half-pixel shift). The
//! functions here do not rescale anything; see [`scale_to_eval`].
//!
//! Values are fractions in `[0, 1]` (papers print them x100), except the median trajectory
//! error, which is in pixels. Where the reference divides 0 by 0
//! (a video with no point to evaluate), the value is NaN, as numpy gives, and NaN propagates
//! through the averages ([`mean`]) exactly as `numpy.mean` does.
//!
//! Every function validates the shapes of its inputs and returns
//! [`Error::Invalid`] on a mismatch; none panics on bad input.

use std::collections::BTreeMap;

use ndarray::{ArrayView2, ArrayView3};

use crate::error::{Error, Result};

pub mod pips;
pub mod tapvid;
pub mod tapvid3d;

#[cfg(test)]
mod golden;

pub use pips::{pips_metrics, visibility_accuracy};
pub use tapvid::{
    sample_queries, sample_queries_strided, tapvid_metrics, tapvid_metrics_trackwise, QueryMode,
    QuerySet, DEFAULT_QUERY_STRIDE, TAPVID_THRESHOLDS,
};
pub use tapvid3d::{eval_intrinsics, tapvid3d_metrics, Scaling, Thresholds3d};

/// The resolution (pixels on each side) at which tapnet scores TAP-Vid and TAP-Vid-3D.
pub const EVAL_RESOLUTION: u32 = 256;

/// One video's metrics (or the mean over videos): metric name -> value.
///
/// Serialises as a plain JSON object; NaN values become `null` in `serde_json`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
#[serde(transparent)]
pub struct Metrics(pub BTreeMap<String, f64>);

impl Metrics {
    /// The value of `key`, if present.
    pub fn get(&self, key: &str) -> Option<f64> {
        self.0.get(key).copied()
    }

    /// Sets `key` to `value`.
    pub fn insert(&mut self, key: impl Into<String>, value: f64) {
        self.0.insert(key.into(), value);
    }

    /// Number of metrics.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are no metrics.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Iterates over (name, value) in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, f64)> {
        self.0.iter().map(|(k, v)| (k.as_str(), *v))
    }
}

/// The plain mean over videos of every metric, as `numpy.mean` computes it over the list of
/// per-video values (tapnet's `get_average_over_metrics`): NaN in any video makes the mean NaN.
///
/// The keys are those of the first video; a key that another video lacks counts as NaN there.
/// The sum uses numpy's pairwise summation, so the result equals numpy's to the last bit.
/// (tapnet's TAP-Vid training loop instead sums per-batch values in float32 with JAX and divides
/// by the count; that differs from this by float32 rounding only.) An empty slice gives an empty
/// [`Metrics`].
pub fn mean(videos: &[Metrics]) -> Metrics {
    let mut out = Metrics::default();
    let Some(first) = videos.first() else {
        return out;
    };
    let mut column = Vec::with_capacity(videos.len());
    for key in first.0.keys() {
        column.clear();
        column.extend(videos.iter().map(|m| m.get(key).unwrap_or(f64::NAN)));
        out.insert(key.clone(), numpy_mean(&column));
    }
    out
}

/// Scales raster-convention points `[N, T, 2]` (x, y) from a `width x height` frame to the
/// evaluation resolution `eval_width x eval_height` by pure multiplication, as tapnet does:
/// `x * eval_width / width`, `y * eval_height / height` (computed in f64, stored as f32).
pub fn scale_to_eval(
    tracks: ArrayView3<f32>,
    (width, height): (u32, u32),
    (eval_width, eval_height): (u32, u32),
) -> Result<ndarray::Array3<f32>> {
    if tracks.shape()[2] != 2 {
        return Err(Error::Invalid(format!(
            "scale_to_eval: tracks must be [N, T, 2], got {:?}",
            tracks.shape()
        )));
    }
    if width == 0 || height == 0 {
        return Err(Error::Invalid(format!(
            "scale_to_eval: frame size {width}x{height} is empty"
        )));
    }
    let sx = f64::from(eval_width) / f64::from(width);
    let sy = f64::from(eval_height) / f64::from(height);
    let mut out = tracks.to_owned();
    for mut p in out.rows_mut() {
        p[0] = (f64::from(p[0]) * sx) as f32;
        p[1] = (f64::from(p[1]) * sy) as f32;
    }
    Ok(out)
}

/// numpy's pairwise summation of float64 (`pairwise_sum_DOUBLE` in numpy's `loops_utils`), as
/// `numpy.add.reduce` runs it over one contiguous, uncast array: the whole run at once (the
/// reduction's inner loop grows past the buffer size when no buffering is needed; checked
/// against numpy 2.4 for lengths up to 50 000), starting from the identity 0.
pub(crate) fn numpy_sum(values: &[f64]) -> f64 {
    0.0 + pairwise_sum(values)
}

fn pairwise_sum(a: &[f64]) -> f64 {
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= BLOCK {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - (n % 8) {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `numpy.mean` of float64 values: pairwise sum divided by the count (NaN for no values).
pub(crate) fn numpy_mean(values: &[f64]) -> f64 {
    numpy_sum(values) / values.len() as f64
}

/// numpy's `round` (half to even) of a query time, checked to name a frame of `0..num_frames`.
/// `what` names the caller in the error.
pub(crate) fn query_frame(t: f32, num_frames: usize, what: &str, i: usize) -> Result<usize> {
    let r = t.round_ties_even();
    if !(r >= 0.0 && (r as f64) < num_frames as f64) {
        return Err(Error::Invalid(format!(
            "{what}: query {i} has time {t}, which rounds to no frame of 0..{num_frames}"
        )));
    }
    Ok(r as usize)
}

/// Checks that `a` is `[n, t]`.
pub(crate) fn check2<T>(
    what: &str,
    name: &str,
    a: &ArrayView2<T>,
    n: usize,
    t: usize,
) -> Result<()> {
    if a.shape() != [n, t] {
        return Err(Error::Invalid(format!(
            "{what}: `{name}` has shape {:?}, expected [{n}, {t}]",
            a.shape()
        )));
    }
    Ok(())
}

/// Checks that `a` is `[n, t, d]`.
pub(crate) fn check3<T>(
    what: &str,
    name: &str,
    a: &ArrayView3<T>,
    n: usize,
    t: usize,
    d: usize,
) -> Result<()> {
    if a.shape() != [n, t, d] {
        return Err(Error::Invalid(format!(
            "{what}: `{name}` has shape {:?}, expected [{n}, {t}, {d}]",
            a.shape()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_sum_matches_sequential_for_short_and_blocks_for_long() {
        // Short: plain left-to-right.
        assert_eq!(numpy_sum(&[0.1, 0.2, 0.3]), (0.1 + 0.2) + 0.3);
        // 9 values: 8 accumulators, tree, then the 9th added.
        let v: Vec<f64> = (0..9).map(|i| 0.1 * i as f64).collect();
        let r: Vec<f64> = v[..8].to_vec();
        let expect = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])) + v[8];
        assert_eq!(numpy_sum(&v), expect);
        assert!(numpy_mean(&[]).is_nan());
    }

    #[test]
    fn mean_propagates_nan_and_missing_keys() {
        let mut a = Metrics::default();
        a.insert("x", 1.0);
        a.insert("y", 0.5);
        let mut b = Metrics::default();
        b.insert("x", f64::NAN);
        let m = mean(&[a.clone(), a.clone()]);
        assert_eq!(m.get("x"), Some(1.0));
        assert_eq!(m.get("y"), Some(0.5));
        let m = mean(&[a, b]);
        assert!(m.get("x").unwrap().is_nan());
        assert!(m.get("y").unwrap().is_nan());
        assert!(mean(&[]).is_empty());
    }

    #[test]
    fn metrics_serialise_as_a_plain_map() {
        let mut a = Metrics::default();
        a.insert("average_jaccard", 0.25);
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            r#"{"average_jaccard":0.25}"#
        );
    }

    #[test]
    fn scale_to_eval_is_pure_multiplication() {
        let t = ndarray::Array3::from_shape_vec((1, 1, 2), vec![480.0f32, 240.0]).unwrap();
        let s = scale_to_eval(t.view(), (960, 480), (256, 256)).unwrap();
        assert_eq!(s[[0, 0, 0]], 128.0);
        assert_eq!(s[[0, 0, 1]], 128.0);
        assert!(scale_to_eval(t.view(), (0, 480), (256, 256)).is_err());
    }

    #[test]
    fn query_frame_rounds_half_to_even() {
        assert_eq!(query_frame(2.5, 10, "t", 0).unwrap(), 2);
        assert_eq!(query_frame(3.5, 10, "t", 0).unwrap(), 4);
        assert_eq!(query_frame(-0.4, 10, "t", 0).unwrap(), 0);
        assert!(query_frame(-0.6, 10, "t", 0).is_err());
        assert!(query_frame(9.6, 10, "t", 0).is_err());
        assert!(query_frame(f32::NAN, 10, "t", 0).is_err());
    }
}
