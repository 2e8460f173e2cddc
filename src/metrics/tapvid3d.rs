//! TAP-Vid-3D metrics, equal to google-deepmind/tapnet `tapnet/tapvid3d/evaluation/metrics.py`
//! `compute_tapvid3d_metrics` (non-trackwise, `local_neighborhood` scaling not supported).
//!
//! Per video, every (track, frame) counts, the query frame included (tapnet's
//! `evaluation_weights` are all ones):
//!
//! 1. The prediction is rescaled ([`Scaling`]); the default, median scaling, sets the entries
//!    where the ground truth *or* the prediction is occluded to NaN, takes the norms
//!    `|X| = sqrt(max(1e-12, x^2 + y^2 + z^2))` and multiplies the prediction by
//!    `s = nanmedian |X_gt| / nanmedian |X_pred|` over all (n, t).
//! 2. A point is within threshold d when `|X'_pred - X_gt|^2 < tau_d^2` (strict), with
//!    `tau_d = d * Z_gt / sqrt(fx * fy)` for d in {1, 2, 4, 8, 16} ([`Thresholds3d`]); the
//!    intrinsics are those of the 256-pixel evaluation resolution ([`eval_intrinsics`]).
//! 3. `occlusion_accuracy`, `pts_within_d`, `jaccard_d` are the 2D formulas with every frame
//!    evaluated; `average_pts_within_thresh` (APD) and `average_jaccard` (3D-AJ) are the plain
//!    means over the thresholds.
//!
//! Arithmetic follows numpy's dtypes for float32 inputs: median and mean scaling work in
//! float64 (the NaN mask is a float64 array); `none`, `per_trajectory` and `reproduce_2d` keep the
//! prediction in float32, so the distance is computed in float32.
//!
//! Inputs are per track, `[n, T]` / `[n, T, 3]` (tapnet's order `'n t'`; its evaluation script
//! passes `'t n'` arrays, which the caller transposes). 3D positions are metres in the camera
//! frame; nothing is rescaled to 256 but the intrinsics.

use ndarray::{ArrayView2, ArrayView3};

use super::{check2, check3, numpy_mean, numpy_sum, query_frame, Metrics};
use crate::error::{Error, Result};

/// How the predicted 3D tracks are rescaled to the ground truth's global scale (tapnet's
/// `scaling` argument).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scaling {
    /// `nanmedian |X_gt| / nanmedian |X_pred|` over the entries visible in both (the default).
    Median,
    /// As `Median` with the mean.
    Mean,
    /// No rescaling.
    None,
    /// Per track: ground-truth depth over predicted depth at the query frame.
    PerTrajectory,
    /// As `Median` over the query frames only.
    MedianOnQueries,
    /// Per entry: ground-truth depth over predicted depth (reproduces 2D thresholds).
    #[value(name = "reproduce-2d")]
    #[serde(rename = "reproduce_2d")]
    Reproduce2d,
}

/// The distance thresholds of the 3D metrics.
#[derive(Clone, Debug, PartialEq)]
pub enum Thresholds3d {
    /// tapnet's default: `tau = d * Z_gt / sqrt(fx * fy)` for d in {1, 2, 4, 8, 16} pixels; keys
    /// `pts_within_{d}`, `jaccard_{d}`.
    DepthAdaptive,
    /// tapnet's `use_fixed_metric_threshold`: {0.01, 0.04, 0.16, 0.64, 2.56} metres, keyed by
    /// the pixel threshold they replace (`pts_within_1` is 0.01 m), as tapnet does.
    FixedTapnet,
    /// Any fixed set in metres, e.g. St4RTrack's / PointSt3R's `[0.1, 0.3, 0.5, 1.0]`; keys
    /// `pts_within_{d}m`, `jaccard_{d}m` (`pts_within_0.1m`, `pts_within_1m`). The averages are
    /// over this set. This is tapnet's formula with the thresholds replaced; St4RTrack's own code
    /// was not available to cross-check.
    Fixed(Vec<f64>),
}

/// tapnet's map from pixel threshold to fixed metric threshold (`PIXEL_TO_FIXED_METRIC_THRESH`).
pub const FIXED_METRIC_THRESHOLDS: [(u32, f64); 5] =
    [(1, 0.01), (2, 0.04), (4, 0.16), (8, 0.64), (16, 2.56)];

/// PointSt3R's (St4RTrack's) fixed APD thresholds, metres.
pub const ST4RTRACK_THRESHOLDS: [f64; 4] = [0.1, 0.3, 0.5, 1.0];

/// Intrinsics `[fx, fy, cx, cy]` of a `width x height` video rescaled to the evaluation
/// resolution as tapnet's `evaluate_model.py` does: multiplied by
/// `resolution / min(height, width)` (the smaller side becomes `resolution`, 256 for the
/// published numbers), in float64 as numpy 2 computes it.
pub fn eval_intrinsics(
    fx_fy_cx_cy: [f64; 4],
    (width, height): (u32, u32),
    resolution: u32,
) -> Result<[f64; 4]> {
    let smallest = width.min(height);
    if smallest == 0 {
        return Err(Error::Invalid(format!(
            "eval_intrinsics: frame size {width}x{height} is empty"
        )));
    }
    let s = f64::from(resolution) / f64::from(smallest);
    Ok(fx_fy_cx_cy.map(|v| v * s))
}

/// How the scaled prediction is represented, following numpy's dtypes.
enum Scale {
    /// One float64 factor for the video: the prediction becomes float64.
    Video(f64),
    /// A float32 factor per (track, frame), row-major `[n, T]`: the prediction stays float32.
    Entry(Vec<f32>),
}

/// Entry `(i, t)` of an `[n, T, 3]` array.
fn point(a: &ArrayView3<f32>, i: usize, t: usize) -> [f32; 3] {
    [a[[i, t, 0]], a[[i, t, 1]], a[[i, t, 2]]]
}

/// `np.maximum(1e-12, x)` on float32 (NaN propagates).
fn floor_eps(x: f32) -> f32 {
    const EPS: f32 = 1e-12;
    if x.is_nan() || x >= EPS {
        x
    } else {
        EPS
    }
}

/// `sqrt(max(1e-12, x^2 + y^2 + z^2))` in float32, as numpy computes it.
fn norm32(p: [f32; 3]) -> f32 {
    floor_eps(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
}

/// numpy's `nanmedian` of float64 values (the median of the non-NaN ones; NaN if none).
fn nanmedian(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let h = v.len() / 2;
    if v.len() % 2 == 1 {
        v[h]
    } else {
        (v[h - 1] + v[h]) / 2.0
    }
}

/// numpy's `nanmean` of float64 values: the pairwise sum with NaN replaced by 0, over the count.
fn nanmean(values: &[f64]) -> f64 {
    let zeroed: Vec<f64> = values
        .iter()
        .map(|&x| if x.is_nan() { 0.0 } else { x })
        .collect();
    let count = values.iter().filter(|x| !x.is_nan()).count();
    numpy_sum(&zeroed) / count as f64
}

/// tapnet's `compute_tapvid3d_metrics` for one video.
///
/// * `gt_occluded`, `pred_occluded`: `[n, T]`, true = occluded.
/// * `gt_tracks`, `pred_tracks`: `[n, T, 3]` (X, Y, Z) metres, camera frame.
/// * `intrinsics`: `[fx, fy, cx, cy]` at the evaluation resolution ([`eval_intrinsics`]); only
///   used by [`Thresholds3d::DepthAdaptive`].
/// * `query_points`: `[n, 3]` (t, y, x), needed by [`Scaling::PerTrajectory`] and
///   [`Scaling::MedianOnQueries`] only; t is rounded half to even.
///
/// Keys: `occlusion_accuracy`, `pts_within_*`, `jaccard_*` (names from [`Thresholds3d`]),
/// `average_pts_within_thresh` (APD), `average_jaccard` (3D-AJ). NaN where numpy divides 0 by 0
/// (no visible point) and, with median scaling, where no entry is visible in both (the scale
/// is NaN and every prediction misses).
#[allow(clippy::too_many_arguments)]
pub fn tapvid3d_metrics(
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    intrinsics: [f64; 4],
    scaling: Scaling,
    query_points: Option<ArrayView2<f32>>,
    thresholds: &Thresholds3d,
) -> Result<Metrics> {
    tapvid3d_metrics_with_depth(
        gt_occluded,
        gt_tracks,
        pred_occluded,
        pred_tracks,
        intrinsics,
        scaling,
        query_points,
        thresholds,
        None,
    )
}

/// [`tapvid3d_metrics`] where the depth-adaptive thresholds take their depth from
/// `threshold_depth` (`[n, T]`) instead of the ground truth's Z.
///
/// For tracks scored in another camera than the one each frame was seen from (the evaluation
/// scores our tracks in the query frame's camera, `crate::eval::three_d`): the threshold
/// `d * Z / sqrt(fx fy)` is the size of `d` pixels at the point's depth *in the frame where it
/// is seen*, which is the ground truth's Z only when every frame has the query frame's
/// camera. With `None`, or where every entry equals the ground truth's Z, this is
/// [`tapvid3d_metrics`] exactly.
#[allow(clippy::too_many_arguments)]
pub fn tapvid3d_metrics_with_depth(
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    intrinsics: [f64; 4],
    scaling: Scaling,
    query_points: Option<ArrayView2<f32>>,
    thresholds: &Thresholds3d,
    threshold_depth: Option<ArrayView2<f32>>,
) -> Result<Metrics> {
    const WHAT: &str = "tapvid3d_metrics";
    let (n, num_frames) = gt_occluded.dim();
    check3(WHAT, "gt_tracks", &gt_tracks, n, num_frames, 3)?;
    check2(WHAT, "pred_occluded", &pred_occluded, n, num_frames)?;
    check3(WHAT, "pred_tracks", &pred_tracks, n, num_frames, 3)?;
    if let Some(d) = &threshold_depth {
        check2(WHAT, "threshold_depth", d, n, num_frames)?;
    }
    let gt = |i: usize, t: usize| point(&gt_tracks, i, t);
    let pred = |i: usize, t: usize| point(&pred_tracks, i, t);

    let scale = scale_of(
        gt_occluded,
        gt_tracks,
        pred_occluded,
        pred_tracks,
        scaling,
        query_points,
    )?;

    // Squared distance of the scaled prediction, as f64 for the comparison.
    let dist_sq = |i: usize, t: usize| -> f64 {
        let g = gt(i, t);
        let p = pred(i, t);
        match &scale {
            Scale::Video(s) => {
                let d: [f64; 3] = std::array::from_fn(|k| f64::from(p[k]) * s - f64::from(g[k]));
                d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            }
            Scale::Entry(f) => {
                let s = f[i * num_frames + t];
                let d: [f32; 3] = std::array::from_fn(|k| p[k] * s - g[k]);
                f64::from(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            }
        }
    };

    // Threshold set: names and squared thresholds per entry.
    let (names, fixed_sq): (Vec<String>, Option<Vec<f64>>) = match thresholds {
        Thresholds3d::DepthAdaptive => (
            FIXED_METRIC_THRESHOLDS
                .iter()
                .map(|(d, _)| d.to_string())
                .collect(),
            None,
        ),
        Thresholds3d::FixedTapnet => (
            FIXED_METRIC_THRESHOLDS
                .iter()
                .map(|(d, _)| d.to_string())
                .collect(),
            Some(FIXED_METRIC_THRESHOLDS.iter().map(|(_, m)| m * m).collect()),
        ),
        Thresholds3d::Fixed(ms) => {
            if ms.is_empty() || ms.iter().any(|m| !m.is_finite()) {
                return Err(Error::Invalid(format!(
                    "{WHAT}: fixed thresholds must be a non-empty list of finite metres, got \
                     {ms:?}"
                )));
            }
            (
                ms.iter().map(|m| format!("{m}m")).collect(),
                Some(ms.iter().map(|m| m * m).collect()),
            )
        }
    };
    let k_count = names.len();
    let mean_focal = (intrinsics[0] * intrinsics[1]).sqrt();
    let pixel_d: [f64; 5] = FIXED_METRIC_THRESHOLDS.map(|(d, _)| f64::from(d));

    let mut occ_correct = 0u64;
    let mut visible_count = 0u64;
    let mut correct = vec![0u64; k_count];
    let mut true_pos = vec![0u64; k_count];
    let mut false_pos = vec![0u64; k_count];
    for i in 0..n {
        for t in 0..num_frames {
            let gt_occ = gt_occluded[[i, t]];
            let pred_occ = pred_occluded[[i, t]];
            let visible = !gt_occ;
            let pred_visible = !pred_occ;
            occ_correct += u64::from(gt_occ == pred_occ);
            visible_count += u64::from(visible);
            let d2 = dist_sq(i, t);
            let depth = threshold_depth.as_ref().map_or(gt(i, t)[2], |d| d[[i, t]]);
            let multiplier = f64::from(depth) / mean_focal;
            for k in 0..k_count {
                let th_sq = match &fixed_sq {
                    Some(v) => v[k],
                    None => {
                        let th = pixel_d[k] * multiplier;
                        th * th
                    }
                };
                let within = d2 < th_sq;
                let is_correct = within && visible;
                correct[k] += u64::from(is_correct);
                true_pos[k] += u64::from(is_correct && pred_visible);
                false_pos[k] += u64::from(pred_visible && (!visible || !within));
            }
        }
    }

    let div = |a: u64, b: u64| a as f64 / b as f64;
    let mut m = Metrics::default();
    m.insert(
        "occlusion_accuracy",
        div(occ_correct, (n * num_frames) as u64),
    );
    let mut within = Vec::with_capacity(k_count);
    let mut jaccard = Vec::with_capacity(k_count);
    for (k, name) in names.iter().enumerate() {
        let w = div(correct[k], visible_count);
        let j = div(true_pos[k], visible_count + false_pos[k]);
        m.insert(format!("pts_within_{name}"), w);
        m.insert(format!("jaccard_{name}"), j);
        within.push(w);
        jaccard.push(j);
    }
    m.insert("average_jaccard", numpy_mean(&jaccard));
    m.insert("average_pts_within_thresh", numpy_mean(&within));
    Ok(m)
}

/// The factor tapnet's video-level scalings (`median`, `mean`, `median_on_queries`) multiply
/// the prediction by, as [`tapvid3d_metrics`] computes it (float64); `None` for the scalings
/// that scale per track or per entry. Shapes as [`tapvid3d_metrics`]. For scoring a subset of
/// a video's tracks with the whole video's scale.
pub fn video_scale(
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    scaling: Scaling,
    query_points: Option<ArrayView2<f32>>,
) -> Result<Option<f64>> {
    const WHAT: &str = "video_scale";
    let (n, num_frames) = gt_occluded.dim();
    check3(WHAT, "gt_tracks", &gt_tracks, n, num_frames, 3)?;
    check2(WHAT, "pred_occluded", &pred_occluded, n, num_frames)?;
    check3(WHAT, "pred_tracks", &pred_tracks, n, num_frames, 3)?;
    Ok(
        match scale_of(
            gt_occluded,
            gt_tracks,
            pred_occluded,
            pred_tracks,
            scaling,
            query_points,
        )? {
            Scale::Video(s) => Some(s),
            Scale::Entry(_) => None,
        },
    )
}

/// The scaling of the prediction (shapes checked by the caller).
fn scale_of(
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    scaling: Scaling,
    query_points: Option<ArrayView2<f32>>,
) -> Result<Scale> {
    const WHAT: &str = "tapvid3d_metrics";
    let (n, num_frames) = gt_occluded.dim();
    let gt = |i: usize, t: usize| point(&gt_tracks, i, t);
    let pred = |i: usize, t: usize| point(&pred_tracks, i, t);

    // Query frames, for the scalings that need them.
    let query_frames = || -> Result<Vec<usize>> {
        let q = query_points.ok_or_else(|| {
            Error::Invalid(format!(
                "{WHAT}: scaling {scaling:?} needs the query points, none were given"
            ))
        })?;
        if q.shape() != [n, 3] {
            return Err(Error::Invalid(format!(
                "{WHAT}: `query_points` has shape {:?}, expected [{n}, 3]",
                q.shape()
            )));
        }
        (0..n)
            .map(|i| query_frame(q[[i, 0]], num_frames, WHAT, i))
            .collect()
    };

    // Norms with the entries occluded in either set to NaN (float64), row-major [n, T].
    let masked_norms = || {
        let mut g = Vec::with_capacity(n * num_frames);
        let mut p = Vec::with_capacity(n * num_frames);
        for i in 0..n {
            for t in 0..num_frames {
                if gt_occluded[[i, t]] || pred_occluded[[i, t]] {
                    g.push(f64::NAN);
                    p.push(f64::NAN);
                } else {
                    g.push(f64::from(norm32(gt(i, t))));
                    p.push(f64::from(norm32(pred(i, t))));
                }
            }
        }
        (g, p)
    };

    let scale = match scaling {
        Scaling::Median => {
            let (g, p) = masked_norms();
            Scale::Video(nanmedian(&g) / nanmedian(&p))
        }
        Scaling::Mean => {
            let (g, p) = masked_norms();
            Scale::Video(nanmean(&g) / nanmean(&p))
        }
        Scaling::MedianOnQueries => {
            let q = query_frames()?;
            let (g, p) = masked_norms();
            let gq: Vec<f64> = (0..n).map(|i| g[i * num_frames + q[i]]).collect();
            let pq: Vec<f64> = (0..n).map(|i| p[i * num_frames + q[i]]).collect();
            Scale::Video(nanmedian(&gq) / nanmedian(&pq))
        }
        Scaling::None => Scale::Entry(vec![1.0; n * num_frames]),
        Scaling::PerTrajectory => {
            let q = query_frames()?;
            let mut f = Vec::with_capacity(n * num_frames);
            for (i, &qi) in q.iter().enumerate() {
                let s = floor_eps(gt(i, qi)[2]) / floor_eps(pred(i, qi)[2]);
                f.extend(std::iter::repeat_n(s, num_frames));
            }
            Scale::Entry(f)
        }
        Scaling::Reproduce2d => {
            let mut f = Vec::with_capacity(n * num_frames);
            for i in 0..n {
                for t in 0..num_frames {
                    f.push(gt(i, t)[2] / pred(i, t)[2]);
                }
            }
            Scale::Entry(f)
        }
    };
    Ok(scale)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array2, Array3};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-15
    }

    fn points(p: &[[[f32; 3]; 4]]) -> Array3<f32> {
        Array3::from_shape_fn((p.len(), 4, 3), |(i, t, k)| p[i][t][k])
    }

    #[test]
    fn fixed_thresholds_hand_computed_every_frame_counts() {
        // One track at (0, 0, 1), visible at t0..t2, occluded at t3; no rescaling.
        // Prediction: x off by 0.005 (vis), 0.1 (occ), 1.0 (vis), anywhere at t3 (vis).
        let gt = points(&[[[0.0, 0.0, 1.0]; 4]]);
        let pred = points(&[[
            [0.005, 0.0, 1.0],
            [0.1, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [9.0, 0.0, 1.0],
        ]]);
        let gt_occ = array![[false, false, false, true]];
        let pred_occ = array![[false, true, false, false]];
        let m = tapvid3d_metrics(
            gt_occ.view(),
            gt.view(),
            pred_occ.view(),
            pred.view(),
            [1.0; 4],
            Scaling::None,
            None,
            &Thresholds3d::FixedTapnet,
        )
        .unwrap();
        // OA over all 4 frames (the query frame too): t0 right, t1 wrong, t2 right, t3 wrong.
        assert!(close(m.get("occlusion_accuracy").unwrap(), 0.5));
        // Visible: 3. Within 0.01: {0.005}; 0.04: same; 0.16: + 0.1; 0.64: same; 2.56: + 1.0.
        let within = [1.0, 1.0, 2.0, 2.0, 3.0].map(|c| c / 3.0);
        // TP (predicted visible too): 1, 1, 1, 1, 2. FP: t3 always, t2 below 2.56: 2,2,2,2,1.
        let jaccard = [0.2, 0.2, 0.2, 0.2, 0.5];
        for (k, d) in ["1", "2", "4", "8", "16"].iter().enumerate() {
            assert!(
                close(m.get(&format!("pts_within_{d}")).unwrap(), within[k]),
                "{d}"
            );
            assert!(
                close(m.get(&format!("jaccard_{d}")).unwrap(), jaccard[k]),
                "{d}"
            );
        }
        assert!(close(
            m.get("average_pts_within_thresh").unwrap(),
            within.iter().sum::<f64>() / 5.0
        ));
        assert!(close(m.get("average_jaccard").unwrap(), 1.3 / 5.0));
        // St4RTrack's set [0.1, 0.3, 0.5, 1.0] m. Within 0.3: {0.005, 0.1} = 2/3. Within 1.0:
        // the offset of exactly 1.0 is not < 1 (strict; both sides exact): 2/3. (0.1 itself is
        // left out: 0.1f32 squared in float32 against 0.1 * 0.1 in float64 is no clean edge.)
        let m = tapvid3d_metrics(
            gt_occ.view(),
            gt.view(),
            pred_occ.view(),
            pred.view(),
            [1.0; 4],
            Scaling::None,
            None,
            &Thresholds3d::Fixed(ST4RTRACK_THRESHOLDS.to_vec()),
        )
        .unwrap();
        assert!(close(m.get("pts_within_0.3m").unwrap(), 2.0 / 3.0));
        assert!(close(m.get("pts_within_1m").unwrap(), 2.0 / 3.0));
        assert!(m.get("jaccard_0.5m").is_some());
        assert_eq!(m.len(), 2 * 4 + 3);
    }

    #[test]
    fn median_scaling_uses_entries_visible_in_both() {
        // Track 0 at depth 2 then 4, track 1 at depth 1 then occluded in the ground truth.
        // The prediction is twice the truth, except a wild point where the truth is occluded.
        let gt = Array3::from_shape_vec(
            (2, 2, 3),
            vec![0.0, 0.0, 2.0, 0.0, 0.0, 4.0, 0.0, 0.0, 1.0, 0.0, 0.0, 7.0],
        )
        .unwrap();
        let pred = Array3::from_shape_vec(
            (2, 2, 3),
            vec![0.0, 0.0, 4.0, 0.0, 0.0, 8.0, 0.0, 0.0, 2.0, 100.0, 0.0, 0.0],
        )
        .unwrap();
        let gt_occ = array![[false, false], [false, true]];
        let pred_occ = array![[false, false], [false, false]];
        // Norms visible in both: gt {2, 4, 1} -> median 2, pred {4, 8, 2} -> 4: s = 1/2 and
        // the scaled prediction is exact: every visible point within every threshold. Had the
        // wild point counted, the scale would be (2+4)/2 / ((4+8)/2) = 1/2 as well, so also
        // check `mean`: (2+4+1)/3 / ((4+8+2)/3) = 1/2 too; both exact.
        for scaling in [Scaling::Median, Scaling::Mean] {
            let m = tapvid3d_metrics(
                gt_occ.view(),
                gt.view(),
                pred_occ.view(),
                pred.view(),
                [100.0, 100.0, 0.0, 0.0],
                scaling,
                None,
                &Thresholds3d::DepthAdaptive,
            )
            .unwrap();
            assert_eq!(m.get("pts_within_1"), Some(1.0), "{scaling:?}");
            // The wild point is predicted visible where the truth is occluded: one FP.
            assert!(close(m.get("jaccard_1").unwrap(), 3.0 / 4.0));
            assert!(close(m.get("occlusion_accuracy").unwrap(), 3.0 / 4.0));
        }
        // Unscaled, the prediction is off by its own depth: tau_16 = 16 * Z / 100 < Z.
        let m = tapvid3d_metrics(
            gt_occ.view(),
            gt.view(),
            pred_occ.view(),
            pred.view(),
            [100.0, 100.0, 0.0, 0.0],
            Scaling::None,
            None,
            &Thresholds3d::DepthAdaptive,
        )
        .unwrap();
        assert_eq!(m.get("pts_within_16"), Some(0.0));
        // Nothing visible in both: nanmedian of nothing is NaN, every prediction misses.
        let all = array![[true, true], [true, true]];
        let m = tapvid3d_metrics(
            gt_occ.view(),
            gt.view(),
            all.view(),
            pred.view(),
            [100.0, 100.0, 0.0, 0.0],
            Scaling::Median,
            None,
            &Thresholds3d::DepthAdaptive,
        )
        .unwrap();
        assert_eq!(m.get("pts_within_1"), Some(0.0));
        assert_eq!(m.get("jaccard_1"), Some(0.0));
    }

    #[test]
    fn depth_adaptive_thresholds_use_eval_intrinsics() {
        // Z = 4, x off by 0.1. A 1024x512 video with fx = 50, fy = 200: at 256 the intrinsics
        // are halved (256 / min(512, 1024)): sqrt(25 * 100) = 50, tau_d = d * 4 / 50 =
        // 0.08 d: the 0.1 miss is within d >= 2. With the raw intrinsics (sqrt = 100,
        // tau = 0.04 d) it is within d >= 4 only.
        let gt = Array3::from_shape_vec((1, 1, 3), vec![0.0f32, 0.0, 4.0]).unwrap();
        let pred = Array3::from_shape_vec((1, 1, 3), vec![0.1f32, 0.0, 4.0]).unwrap();
        let vis = array![[false]];
        let intr = eval_intrinsics([50.0, 200.0, 512.0, 256.0], (1024, 512), 256).unwrap();
        assert_eq!(intr, [25.0, 100.0, 256.0, 128.0]);
        let within = |intr| {
            let m = tapvid3d_metrics(
                vis.view(),
                gt.view(),
                vis.view(),
                pred.view(),
                intr,
                Scaling::None,
                None,
                &Thresholds3d::DepthAdaptive,
            )
            .unwrap();
            [1, 2, 4, 8, 16].map(|d| m.get(&format!("pts_within_{d}")).unwrap())
        };
        assert_eq!(within(intr), [0.0, 1.0, 1.0, 1.0, 1.0]);
        assert_eq!(within([50.0, 200.0, 0.0, 0.0]), [0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(eval_intrinsics([1.0; 4], (0, 5), 256).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let gt = Array3::<f32>::zeros((2, 3, 3));
        let occ = Array2::from_elem((2, 3), false);
        let run = |pred: &Array3<f32>, pocc: &Array2<bool>, s, q: Option<ArrayView2<f32>>, t| {
            tapvid3d_metrics(
                occ.view(),
                gt.view(),
                pocc.view(),
                pred.view(),
                [1.0; 4],
                s,
                q,
                t,
            )
        };
        let two_d = Array3::<f32>::zeros((2, 3, 2));
        let r = run(
            &two_d,
            &occ,
            Scaling::Median,
            None,
            &Thresholds3d::DepthAdaptive,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("pred_tracks")));
        let short = Array2::from_elem((2, 2), false);
        assert!(run(
            &gt,
            &short,
            Scaling::Median,
            None,
            &Thresholds3d::DepthAdaptive
        )
        .is_err());
        let r = run(
            &gt,
            &occ,
            Scaling::PerTrajectory,
            None,
            &Thresholds3d::DepthAdaptive,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("query points")));
        let q = Array2::<f32>::zeros((1, 3));
        let r = run(
            &gt,
            &occ,
            Scaling::MedianOnQueries,
            Some(q.view()),
            &Thresholds3d::DepthAdaptive,
        );
        assert!(r.is_err());
        let q = array![[0.0f32, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let r = run(
            &gt,
            &occ,
            Scaling::PerTrajectory,
            Some(q.view()),
            &Thresholds3d::DepthAdaptive,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("query 1")));
        let r = run(
            &gt,
            &occ,
            Scaling::Median,
            None,
            &Thresholds3d::Fixed(vec![]),
        );
        assert!(r.is_err());
    }
}
