//! TAP-Vid 2D metrics and query sampling, equal to google-deepmind/tapnet
//! `tapnet/tapvid/evaluation_datasets.py` (`compute_tapvid_metrics`, `sample_queries_first`,
//! `sample_queries_strided`).
//!
//! Per video, with `q_i = round_half_even(query t of i)`, `V = !gt_occluded`,
//! `P = !pred_occluded` and the evaluated frames `E` (query mode `first`: `t > q_i`; `strided`:
//! `t != q_i`):
//!
//! * `occlusion_accuracy = sum E*[pred_occ == gt_occ] / sum E`
//! * `W_d = [dx^2 + dy^2 < d^2]` (strict), d in {1, 2, 4, 8, 16}, in float64 arithmetic as in
//!   tapnet's pipeline, whose readers make the targets float64 (`points * np.array([W, H])`).
//!   For bit-exact hits at a threshold's edge, form 256-space targets as the dataset's normalised
//!   float32 points times 256 (exact), not as stored-frame pixels times 256 / W.
//! * `pts_within_d = sum E*V*W_d / sum E*V` (predicted visibility ignored)
//! * `jaccard_d = sum E*V*P*W_d / (sum E*V + sum E*P*(!V | !W_d))`
//! * `average_jaccard` and `average_pts_within_thresh`: the mean over the five d.
//!
//! Coordinates must already be at the evaluation resolution (tapnet: 256x256, see the
//! [module docs](super)).

use ndarray::{Array2, ArrayView2, ArrayView3};

use super::{check2, check3, query_frame, Metrics};
use crate::error::{Error, Result};

/// The pixel thresholds of TAP-Vid (at 256x256).
pub const TAPVID_THRESHOLDS: [u32; 5] = [1, 2, 4, 8, 16];

/// tapnet's query stride for the `strided` mode.
pub const DEFAULT_QUERY_STRIDE: usize = 5;

/// How queries are sampled from the ground truth, and so which frames are scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum QueryMode {
    /// One query per track at its first visible frame; only frames after it are scored.
    First,
    /// Queries every [`DEFAULT_QUERY_STRIDE`] frames; every frame but the query's is scored.
    Strided,
}

impl QueryMode {
    /// tapnet's name of the mode (`"first"`, `"strided"`).
    pub fn as_str(self) -> &'static str {
        match self {
            QueryMode::First => "first",
            QueryMode::Strided => "strided",
        }
    }
}

impl std::fmt::Display for QueryMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Queries sampled from a video's ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct QuerySet {
    /// For each query, the index of the ground-truth track it was sampled from (a track can
    /// appear several times in strided mode).
    pub track: Vec<usize>,
    /// `[n, 3]` as (t, y, x), tapnet's order; t is a frame index, (x, y) the ground-truth
    /// position there (same units as the tracks given to [`sample_queries`]).
    pub query_points: Array2<f32>,
}

impl QuerySet {
    /// Number of queries.
    pub fn len(&self) -> usize {
        self.track.len()
    }

    /// Whether there are no queries.
    pub fn is_empty(&self) -> bool {
        self.track.is_empty()
    }

    /// The rows of a per-track `[N, T]` array for each query, `[n, T]` (e.g. the ground-truth
    /// occlusion to score against).
    pub fn gather2<T: Clone>(&self, a: ArrayView2<T>) -> Result<Array2<T>> {
        if let Some(&bad) = self.track.iter().find(|&&i| i >= a.shape()[0]) {
            return Err(Error::Invalid(format!(
                "QuerySet::gather2: query names track {bad}, the array has {}",
                a.shape()[0]
            )));
        }
        Ok(a.select(ndarray::Axis(0), &self.track))
    }

    /// The tracks of a per-track `[N, T, D]` array for each query, `[n, T, D]`.
    pub fn gather3<T: Clone>(&self, a: ArrayView3<T>) -> Result<ndarray::Array3<T>> {
        if let Some(&bad) = self.track.iter().find(|&&i| i >= a.shape()[0]) {
            return Err(Error::Invalid(format!(
                "QuerySet::gather3: query names track {bad}, the array has {}",
                a.shape()[0]
            )));
        }
        Ok(a.select(ndarray::Axis(0), &self.track))
    }
}

/// Samples queries from ground truth as tapnet does.
///
/// * [`QueryMode::First`] (`sample_queries_first`): tracks never visible are dropped; each other
///   track gives one query at its first non-occluded frame, in dataset order.
/// * [`QueryMode::Strided`] (`sample_queries_strided`, stride [`DEFAULT_QUERY_STRIDE`]): for
///   t = 0, 5, 10, ... every track visible at t gives a query, tracks in dataset order within
///   each t.
///
/// `occluded` is `[N, T]`, `tracks` `[N, T, 2]` as (x, y); the query is (t, y, x) with the
/// ground-truth position at t.
pub fn sample_queries(
    occluded: ArrayView2<bool>,
    tracks: ArrayView3<f32>,
    mode: QueryMode,
) -> Result<QuerySet> {
    match mode {
        QueryMode::First => sample_queries_first(occluded, tracks),
        QueryMode::Strided => sample_queries_strided(occluded, tracks, DEFAULT_QUERY_STRIDE),
    }
}

fn check_gt(what: &str, occluded: &ArrayView2<bool>, tracks: &ArrayView3<f32>) -> Result<()> {
    let (n, t) = occluded.dim();
    check3(what, "tracks", tracks, n, t, 2)
}

fn sample_queries_first(occluded: ArrayView2<bool>, tracks: ArrayView3<f32>) -> Result<QuerySet> {
    check_gt("sample_queries(first)", &occluded, &tracks)?;
    let mut track = Vec::new();
    let mut rows = Vec::new();
    for (i, occ) in occluded.outer_iter().enumerate() {
        if let Some(t) = occ.iter().position(|&o| !o) {
            track.push(i);
            rows.extend([t as f32, tracks[[i, t, 1]], tracks[[i, t, 0]]]);
        }
    }
    let query_points =
        Array2::from_shape_vec((track.len(), 3), rows).expect("three values were pushed per query");
    Ok(QuerySet {
        track,
        query_points,
    })
}

/// tapnet's `sample_queries_strided` with an explicit stride (see [`sample_queries`]).
pub fn sample_queries_strided(
    occluded: ArrayView2<bool>,
    tracks: ArrayView3<f32>,
    stride: usize,
) -> Result<QuerySet> {
    check_gt("sample_queries(strided)", &occluded, &tracks)?;
    if stride == 0 {
        return Err(Error::Invalid(
            "sample_queries(strided): the stride must be at least 1".into(),
        ));
    }
    let (n, num_frames) = occluded.dim();
    let mut track = Vec::new();
    let mut rows = Vec::new();
    for t in (0..num_frames).step_by(stride) {
        for i in 0..n {
            if !occluded[[i, t]] {
                track.push(i);
                rows.extend([t as f32, tracks[[i, t, 1]], tracks[[i, t, 0]]]);
            }
        }
    }
    let query_points =
        Array2::from_shape_vec((track.len(), 3), rows).expect("three values were pushed per query");
    Ok(QuerySet {
        track,
        query_points,
    })
}

/// Integer counts behind the metrics of one track (or a sum of tracks).
#[derive(Clone, Copy, Debug, Default)]
struct Counts {
    evaluated: u64,
    occ_correct: u64,
    visible: u64,
    correct: [u64; 5],
    true_pos: [u64; 5],
    false_pos: [u64; 5],
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.evaluated += o.evaluated;
        self.occ_correct += o.occ_correct;
        self.visible += o.visible;
        for k in 0..5 {
            self.correct[k] += o.correct[k];
            self.true_pos[k] += o.true_pos[k];
            self.false_pos[k] += o.false_pos[k];
        }
    }

    /// The metrics from the counts, with numpy's float64 division (0/0 = NaN) and `np.mean`.
    fn metrics(&self) -> Metrics {
        let mut m = Metrics::default();
        let div = |a: u64, b: u64| a as f64 / b as f64;
        m.insert("occlusion_accuracy", div(self.occ_correct, self.evaluated));
        let mut within = [0.0; 5];
        let mut jaccard = [0.0; 5];
        for (k, d) in TAPVID_THRESHOLDS.iter().enumerate() {
            within[k] = div(self.correct[k], self.visible);
            jaccard[k] = div(self.true_pos[k], self.visible + self.false_pos[k]);
            m.insert(format!("pts_within_{d}"), within[k]);
            m.insert(format!("jaccard_{d}"), jaccard[k]);
        }
        m.insert("average_jaccard", super::numpy_mean(&jaccard));
        m.insert("average_pts_within_thresh", super::numpy_mean(&within));
        m
    }
}

/// Validates the inputs and returns the per-track counts.
fn track_counts(
    query_points: ArrayView2<f32>,
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    mode: QueryMode,
) -> Result<Vec<Counts>> {
    const WHAT: &str = "tapvid_metrics";
    let (n, num_frames) = gt_occluded.dim();
    if query_points.shape() != [n, 3] {
        return Err(Error::Invalid(format!(
            "{WHAT}: `query_points` has shape {:?}, expected [{n}, 3] (one (t, y, x) per track \
             of `gt_occluded` [{n}, {num_frames}])",
            query_points.shape()
        )));
    }
    check3(WHAT, "gt_tracks", &gt_tracks, n, num_frames, 2)?;
    check2(WHAT, "pred_occluded", &pred_occluded, n, num_frames)?;
    check3(WHAT, "pred_tracks", &pred_tracks, n, num_frames, 2)?;

    let thresh_sq: [f64; 5] = TAPVID_THRESHOLDS.map(|d| f64::from(d * d));
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let q = query_frame(query_points[[i, 0]], num_frames, WHAT, i)?;
        let mut c = Counts::default();
        for t in 0..num_frames {
            let evaluated = match mode {
                QueryMode::First => t > q,
                QueryMode::Strided => t != q,
            };
            if !evaluated {
                continue;
            }
            let gt_occ = gt_occluded[[i, t]];
            let pred_occ = pred_occluded[[i, t]];
            let visible = !gt_occ;
            let pred_visible = !pred_occ;
            c.evaluated += 1;
            c.occ_correct += u64::from(gt_occ == pred_occ);
            c.visible += u64::from(visible);
            // numpy: np.sum(np.square(pred - gt), axis=-1) < d^2, in float64: tapnet's readers
            // make the targets float64 (float32 points times an int64 array).
            let dx = f64::from(pred_tracks[[i, t, 0]]) - f64::from(gt_tracks[[i, t, 0]]);
            let dy = f64::from(pred_tracks[[i, t, 1]]) - f64::from(gt_tracks[[i, t, 1]]);
            let dist_sq = dx * dx + dy * dy;
            for (k, &th) in thresh_sq.iter().enumerate() {
                let within = dist_sq < th;
                let correct = within && visible;
                c.correct[k] += u64::from(correct);
                c.true_pos[k] += u64::from(correct && pred_visible);
                c.false_pos[k] += u64::from(pred_visible && (!visible || !within));
            }
        }
        out.push(c);
    }
    Ok(out)
}

/// tapnet's `compute_tapvid_metrics` for one video.
///
/// * `query_points`: `[n, 3]` as (t, y, x); only t is used, rounded half to even (`np.round`)
///   and required to name a frame (tapnet would wrap a negative frame around; we refuse it).
/// * `gt_occluded`, `pred_occluded`: `[n, T]`, true = occluded.
/// * `gt_tracks`, `pred_tracks`: `[n, T, 2]` as (x, y) at the evaluation resolution
///   (256x256 for the published numbers; the caller scales, see [`super::scale_to_eval`]).
///   Occluded ground-truth positions are never used; a NaN prediction is a miss.
///
/// Keys: `occlusion_accuracy`, `pts_within_{1,2,4,8,16}`, `jaccard_{1,2,4,8,16}`,
/// `average_jaccard`, `average_pts_within_thresh`. A video with no evaluated (or no visible)
/// point gives NaN where numpy divides 0 by 0.
pub fn tapvid_metrics(
    query_points: ArrayView2<f32>,
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    mode: QueryMode,
) -> Result<Metrics> {
    let per_track = track_counts(
        query_points,
        gt_occluded,
        gt_tracks,
        pred_occluded,
        pred_tracks,
        mode,
    )?;
    let mut total = Counts::default();
    for c in &per_track {
        total.add(c);
    }
    Ok(total.metrics())
}

/// [`tapvid_metrics`] per track (tapnet's `get_trackwise_metrics=True`): one [`Metrics`] per
/// query, same keys.
pub fn tapvid_metrics_trackwise(
    query_points: ArrayView2<f32>,
    gt_occluded: ArrayView2<bool>,
    gt_tracks: ArrayView3<f32>,
    pred_occluded: ArrayView2<bool>,
    pred_tracks: ArrayView3<f32>,
    mode: QueryMode,
) -> Result<Vec<Metrics>> {
    Ok(track_counts(
        query_points,
        gt_occluded,
        gt_tracks,
        pred_occluded,
        pred_tracks,
        mode,
    )?
    .iter()
    .map(Counts::metrics)
    .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array3};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-15
    }

    /// (gt_occluded, gt_tracks, pred_occluded, pred_tracks, query_points).
    type Video = (
        Array2<bool>,
        Array3<f32>,
        Array2<bool>,
        Array3<f32>,
        Array2<f32>,
    );

    /// Two tracks, five frames. Ground truth:
    /// * track 0 visible everywhere at (10, 10), queried at t = 0;
    /// * track 1 at (50, 50), occluded at t = 0 and t = 4, queried at its first visible t = 1.
    ///
    /// Prediction (distance to the ground truth, predicted visibility):
    /// * track 0: t0 0 vis, t1 0.5 vis, t2 exactly 1 vis, t3 5 (3-4-5) vis, t4 20 vis;
    /// * track 1: t0 anywhere *vis*, t1 0 vis, t2 0 vis, t3 3 *occ*, t4 anywhere *vis*.
    fn video() -> Video {
        let gt_occ = array![
            [false, false, false, false, false],
            [true, false, false, false, true]
        ];
        let mut gt = Array3::zeros((2, 5, 2));
        for t in 0..5 {
            gt[[0, t, 0]] = 10.0;
            gt[[0, t, 1]] = 10.0;
            gt[[1, t, 0]] = 50.0;
            gt[[1, t, 1]] = 50.0;
        }
        let pred_occ = array![
            [false, false, false, false, false],
            [false, false, false, true, false]
        ];
        let mut pred = gt.clone();
        pred[[0, 1, 0]] = 10.5; // d = 0.5
        pred[[0, 2, 0]] = 11.0; // d = 1 exactly: a miss at 1 (strict <), a hit at 2
        pred[[0, 3, 0]] = 13.0; // d = 5
        pred[[0, 3, 1]] = 14.0;
        pred[[0, 4, 0]] = 30.0; // d = 20
        pred[[1, 0, 0]] = 0.0; // gt occluded there: position irrelevant
        pred[[1, 3, 0]] = 53.0; // d = 3, but predicted occluded
        pred[[1, 4, 0]] = 99.0; // gt occluded, predicted visible: a false positive
        let queries = array![[0.0f32, 10.0, 10.0], [1.0, 50.0, 50.0]];
        (gt_occ, gt, pred_occ, pred, queries)
    }

    #[test]
    fn first_mode_hand_computed() {
        let (go, g, po, p, q) = video();
        let m = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            p.view(),
            QueryMode::First,
        )
        .unwrap();
        // Evaluated (t > q): track 0 t1..t4 (4), track 1 t2..t4 (3): E = 7.
        // OA: track 0 all 4 right; track 1 t2 right, t3 (vis, pred occ) wrong, t4 (occ, pred
        // vis) wrong: 5 / 7.
        assert!(close(m.get("occlusion_accuracy").unwrap(), 5.0 / 7.0));
        // GT-visible evaluated points: track 0 d = 0.5, 1, 5, 20; track 1 d = 0, 3: six.
        // < 1: {0.5, 0} = 2; < 2: {0.5, 1, 0} = 3; < 4: + 3 = 4; < 8: + 5 = 5; < 16: 5.
        let within = [2.0, 3.0, 4.0, 5.0, 5.0].map(|c| c / 6.0);
        // TP also needs predicted visible: track 1's d = 3 is predicted occluded.
        // TP: 2, 3, 3, 4, 4.
        // FP (predicted visible, and GT occluded or not within): track 1 t4 always; track 0
        // misses: d1 {1, 5, 20}, d2 {5, 20}, d4 {5, 20}, d8 {20}, d16 {20}.
        // FP: 4, 3, 3, 2, 2; jaccard = TP / (6 + FP).
        let jaccard = [2.0 / 10.0, 3.0 / 9.0, 3.0 / 9.0, 4.0 / 8.0, 4.0 / 8.0];
        for (k, d) in TAPVID_THRESHOLDS.iter().enumerate() {
            assert!(
                close(m.get(&format!("pts_within_{d}")).unwrap(), within[k]),
                "d={d}"
            );
            assert!(
                close(m.get(&format!("jaccard_{d}")).unwrap(), jaccard[k]),
                "d={d}"
            );
        }
        let aj = jaccard.iter().sum::<f64>() / 5.0;
        let pw = within.iter().sum::<f64>() / 5.0;
        assert!(close(m.get("average_jaccard").unwrap(), aj));
        assert!(close(m.get("average_pts_within_thresh").unwrap(), pw));
        assert_eq!(m.len(), 13);
    }

    #[test]
    fn strided_mode_scores_frames_before_the_query() {
        let (go, g, po, p, q) = video();
        let m = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            p.view(),
            QueryMode::Strided,
        )
        .unwrap();
        // Strided evaluates t != q: track 1's t0 joins (GT occluded, predicted visible): E = 8,
        // OA 5 / 8, one more FP at every threshold, the visible points unchanged.
        assert!(close(m.get("occlusion_accuracy").unwrap(), 5.0 / 8.0));
        assert!(close(m.get("pts_within_1").unwrap(), 2.0 / 6.0));
        let jaccard = [2.0 / 11.0, 3.0 / 10.0, 3.0 / 10.0, 4.0 / 9.0, 4.0 / 9.0];
        for (k, d) in TAPVID_THRESHOLDS.iter().enumerate() {
            assert!(
                close(m.get(&format!("jaccard_{d}")).unwrap(), jaccard[k]),
                "d={d}"
            );
        }
    }

    #[test]
    fn trackwise_sums_to_the_video() {
        let (go, g, po, p, q) = video();
        let per = tapvid_metrics_trackwise(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            p.view(),
            QueryMode::First,
        )
        .unwrap();
        assert_eq!(per.len(), 2);
        // Track 0: 4 evaluated, all OA right; d < 1 only the 0.5: 1 / 4.
        assert!(close(per[0].get("occlusion_accuracy").unwrap(), 1.0));
        assert!(close(per[0].get("pts_within_1").unwrap(), 0.25));
        // Track 1: t2 (hit), t3 (d 3, pred occ): pts_within_2 = 1 / 2; jaccard_4 = TP 1 /
        // (2 visible + FP 1 (t4)) = 1 / 3.
        assert!(close(per[1].get("pts_within_2").unwrap(), 0.5));
        assert!(close(per[1].get("jaccard_4").unwrap(), 1.0 / 3.0));
    }

    #[test]
    fn no_visible_evaluation_point_is_nan_like_numpy() {
        // One track visible only at its query frame t = 1, four frames.
        let go = array![[true, false, true, true]];
        let g = Array3::<f32>::zeros((1, 4, 2));
        let q = sample_queries(go.view(), g.view(), QueryMode::First).unwrap();
        assert_eq!(q.track, vec![0]);
        assert_eq!(q.query_points.row(0).to_vec(), vec![1.0, 0.0, 0.0]);
        // Predicted all occluded: evaluated t2, t3 are right (OA 1); no visible point:
        // pts_within = 0/0 = NaN; jaccard = 0 TP / (0 + 0 FP) = NaN; averages NaN.
        let po = array![[true, true, true, true]];
        let m = tapvid_metrics(
            q.query_points.view(),
            go.view(),
            g.view(),
            po.view(),
            g.view(),
            QueryMode::First,
        )
        .unwrap();
        assert_eq!(m.get("occlusion_accuracy"), Some(1.0));
        for d in TAPVID_THRESHOLDS {
            assert!(m.get(&format!("pts_within_{d}")).unwrap().is_nan());
            assert!(m.get(&format!("jaccard_{d}")).unwrap().is_nan());
        }
        assert!(m.get("average_jaccard").unwrap().is_nan());
        assert!(m.get("average_pts_within_thresh").unwrap().is_nan());
        // Predicted visible at t3: one FP, jaccard 0 / (0 + 1) = 0; OA 1 / 2.
        let po = array![[true, true, true, false]];
        let m = tapvid_metrics(
            q.query_points.view(),
            go.view(),
            g.view(),
            po.view(),
            g.view(),
            QueryMode::First,
        )
        .unwrap();
        assert_eq!(m.get("occlusion_accuracy"), Some(0.5));
        assert_eq!(m.get("jaccard_1"), Some(0.0));
        assert!(m.get("pts_within_1").unwrap().is_nan());
    }

    #[test]
    fn query_at_the_last_frame_or_no_track_gives_all_nan() {
        // First mode, query at the last frame: nothing evaluated, OA = 0/0.
        let go = array![[true, true, false]];
        let g = Array3::<f32>::zeros((1, 3, 2));
        let q = array![[2.0f32, 0.0, 0.0]];
        let m = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            go.view(),
            g.view(),
            QueryMode::First,
        )
        .unwrap();
        assert!(m.iter().all(|(_, v)| v.is_nan()));
        // No track at all (every track never visible, dropped by the sampler).
        let go = array![[true, true, true]];
        let qs = sample_queries(go.view(), g.view(), QueryMode::First).unwrap();
        assert!(qs.is_empty());
        let e2 = Array2::<bool>::from_elem((0, 3), false);
        let e3 = Array3::<f32>::zeros((0, 3, 2));
        let m = tapvid_metrics(
            qs.query_points.view(),
            e2.view(),
            e3.view(),
            e2.view(),
            e3.view(),
            QueryMode::Strided,
        )
        .unwrap();
        assert_eq!(m.len(), 13);
        assert!(m.iter().all(|(_, v)| v.is_nan()));
    }

    #[test]
    fn query_time_is_rounded_half_to_even() {
        // q = 1.5 rounds to 2 (numpy), not 1: first mode evaluates only t = 3.
        let go = array![[false, false, false, false]];
        let g = Array3::<f32>::zeros((1, 4, 2));
        let mut po = go.clone();
        po[[0, 2]] = true; // wrong at t2, which must not be scored
        let q = array![[1.5f32, 0.0, 0.0]];
        let m = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            g.view(),
            QueryMode::First,
        )
        .unwrap();
        assert_eq!(m.get("occlusion_accuracy"), Some(1.0));
        // q = 2.5 rounds to 2 as well.
        let q = array![[2.5f32, 0.0, 0.0]];
        let m = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            g.view(),
            QueryMode::First,
        )
        .unwrap();
        assert_eq!(m.get("occlusion_accuracy"), Some(1.0));
    }

    #[test]
    fn strided_sampling_duplicates_tracks_in_dataset_order() {
        // 3 tracks, 11 frames: track 0 visible everywhere, track 1 only at t5, track 2 at t0
        // and t10. Queries at t = 0, 5, 10.
        let mut go = Array2::from_elem((3, 11), true);
        go.row_mut(0).fill(false);
        go[[1, 5]] = false;
        go[[2, 0]] = false;
        go[[2, 10]] = false;
        let mut g = Array3::<f32>::zeros((3, 11, 2));
        for i in 0..3 {
            for t in 0..11 {
                g[[i, t, 0]] = (100 * i + t) as f32; // x
                g[[i, t, 1]] = -((100 * i + t) as f32); // y
            }
        }
        let q = sample_queries(go.view(), g.view(), QueryMode::Strided).unwrap();
        assert_eq!(q.track, vec![0, 2, 0, 1, 0, 2]);
        let expect_t = [0.0, 0.0, 5.0, 5.0, 10.0, 10.0];
        for (k, (&i, &t)) in q.track.iter().zip(&expect_t).enumerate() {
            let x = g[[i, t as usize, 0]];
            let y = g[[i, t as usize, 1]];
            assert_eq!(q.query_points.row(k).to_vec(), vec![t, y, x]);
        }
        let occ = q.gather2(go.view()).unwrap();
        assert_eq!(occ.row(3), go.row(1));
        let tr = q.gather3(g.view()).unwrap();
        assert_eq!(tr.shape(), &[6, 11, 2]);
        // First mode: one query per track at its first visible frame.
        let q = sample_queries(go.view(), g.view(), QueryMode::First).unwrap();
        assert_eq!(q.track, vec![0, 1, 2]);
        assert_eq!(q.query_points.column(0).to_vec(), vec![0.0, 5.0, 0.0]);
        // Perfect predictions from strided queries score 1 everywhere they are defined.
        let q = sample_queries(go.view(), g.view(), QueryMode::Strided).unwrap();
        let occ = q.gather2(go.view()).unwrap();
        let tr = q.gather3(g.view()).unwrap();
        let m = tapvid_metrics(
            q.query_points.view(),
            occ.view(),
            tr.view(),
            occ.view(),
            tr.view(),
            QueryMode::Strided,
        )
        .unwrap();
        assert!(m.iter().all(|(_, v)| v == 1.0));
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let (go, g, po, p, q) = video();
        let bad_q = array![[0.0f32, 0.0, 0.0]];
        let r = tapvid_metrics(
            bad_q.view(),
            go.view(),
            g.view(),
            po.view(),
            p.view(),
            QueryMode::First,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("query_points")));
        let short = p.slice(ndarray::s![.., ..4, ..]).to_owned();
        let r = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            po.view(),
            short.view(),
            QueryMode::First,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("pred_tracks")));
        let r = tapvid_metrics(
            q.view(),
            go.view(),
            g.view(),
            go.t(),
            p.view(),
            QueryMode::First,
        );
        assert!(r.is_err());
        let late = array![[0.0f32, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let r = tapvid_metrics(
            late.view(),
            go.view(),
            g.view(),
            po.view(),
            p.view(),
            QueryMode::First,
        );
        assert!(matches!(r, Err(Error::Invalid(ref s)) if s.contains("query 1")));
        let r = sample_queries(
            go.view(),
            p.slice(ndarray::s![.., .., ..1]),
            QueryMode::First,
        );
        assert!(r.is_err());
        assert!(sample_queries_strided(go.view(), g.view(), 0).is_err());
        let q = sample_queries(go.view(), g.view(), QueryMode::First).unwrap();
        assert!(q.gather2(go.slice(ndarray::s![..1, ..])).is_err());
    }
}
