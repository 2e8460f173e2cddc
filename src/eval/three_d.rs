//! 3D evaluation (`eval --3d`): a tracker's 3D tracks scored against a dataset's 3D ground
//! truth, under tapnet's TAP-Vid-3D protocol and under the PointSt3R paper's.
//!
//! # The frame the tracks are scored in
//! Our 3D tracks are expressed in the camera of each query's *query frame* (view 1 of every
//! pair is the query frame; `pts3d2` is in view 1's camera), so the ground truth is brought
//! there too, query by query, with the dataset's own cameras (OpenCV axes, world-to-camera
//! `E_t` per frame):
//! * world-frame ground truth (synth, PointOdyssey): `X_q = E_q X_w`;
//! * camera-frame ground truth (TAP-Vid-3D: each frame's points in that frame's camera):
//!   `X_q = E_q E_t^-1 X_t` when the clip has `extrinsics_w2c`; without it the camera is taken
//!   to be static (`X_q = X_t`; PStudio's cameras are fixed) and the report says so
//!   ([`Camera::AssumedStatic`]).
//!
//! For a static camera this is tapnet's setting exactly. Where the camera moves, two things
//! depend on the frame: tapnet's median scaling compares norms `|X|` (distances from the camera
//! centre), measured here from the query camera's centre; and the depth-adaptive thresholds
//! `d * Z / sqrt(fx fy)`, which stay those of the frame where the point is seen (`Z` is the
//! point's depth in frame t's camera, as in tapnet; see
//! [`tapvid3d_metrics_with_depth`]).
//!
//! # Queries
//! A dataset that prescribes queries (TAP-Vid-3D's `queries_xyt`, one per track) is queried
//! with them, every track counted, as tapnet's `evaluate_model.py` does; other datasets are
//! sampled with the query mode, as the 2D evaluation samples them. The 2D metrics of the same
//! run score the tracks' 2D positions: with the dataset's queries every frame but the query
//! frame counts (tapnet's `strided` weighting), otherwise the query mode's.
//!
//! # Protocols (both computed on every run)
//! * **tapnet** (`compute_tapvid3d_metrics`): every frame counts, the query frame included;
//!   scaling per [`Options3d::scaling`] (median by default, one factor per video), the
//!   depth-adaptive thresholds for d in 1, 2, 4, 8, 16 pixels at the 256-pixel evaluation
//!   resolution; keys `average_jaccard` (3D-AJ), `average_pts_within_thresh` (APD),
//!   `occlusion_accuracy`.
//! * The dynamic / static splits score their queries with the whole video's scale factor (for
//!   the video-level scalings), so they measure the same 3D tracks as the whole.
//! * **pointst3r** (the paper's 3D table, St4RTrack's protocol): global median scaling (one
//!   factor per video over the entries visible in both, as tapnet's `median`) and the fixed
//!   thresholds 0.1 / 0.3 / 0.5 / 1.0 m; APD is the headline. The paper does not say which
//!   frames count, how occlusion enters, nor whether the median is per video or over the whole
//!   set: we take tapnet's formula with the thresholds replaced (every frame, per video).
//!
//! # Lifting 2D trackers
//! A tracker without 3D output (the static tracker, Lucas-Kanade predictions, ...) is lifted:
//! * [`Lifting::GroundTruthDepth`]: each predicted 2D point is unprojected with the ground
//!   truth's intrinsics at the depth of the *true* point in that frame, then brought to the
//!   query camera with the ground-truth cameras. An upper bound that only a depth sensor and a
//!   calibrated, posed camera give; reports label it so.
//! * [`Lifting::Pointmap`]: each predicted 2D point reads our network's pointmap of the pair
//!   (query frame, target frame) at its pixel (`pts3d2`, in the query camera; in the query
//!   frame itself `pts3d1` at the query pixel, of the pair with the last frame, as the model's
//!   own tracker does): what a user without a depth sensor gets.

use std::sync::Arc;

use ndarray::{Array2, Array3, ArrayView2, ArrayView3, Axis};
use serde::Serialize;

use super::Prediction;
use crate::data::{PointsFrame, Video};
use crate::error::{Error, Result};
use crate::metrics::tapvid3d::{
    eval_intrinsics, tapvid3d_metrics_with_depth, video_scale, Scaling, Thresholds3d,
    ST4RTRACK_THRESHOLDS,
};
use crate::metrics::{self, Metrics, QueryMode, QuerySet, EVAL_RESOLUTION};
use crate::runtime::Network;

/// Where a 2D tracker's 3D positions come from.
#[derive(Clone)]
pub enum Lifting {
    /// The tracker's own 3D output ([`Prediction::xyz`]); an error if it has none.
    Tracker,
    /// Ground-truth depth, intrinsics and cameras (module docs): an upper-bound reference.
    GroundTruthDepth,
    /// Our network's pointmap at each predicted point (module docs).
    Pointmap(Arc<Network>),
}

impl Lifting {
    /// The name reports use.
    pub fn name(&self) -> &'static str {
        match self {
            Lifting::Tracker => "tracker",
            Lifting::GroundTruthDepth => "gt-depth",
            Lifting::Pointmap(_) => "pointmap",
        }
    }
}

impl std::fmt::Debug for Lifting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How `eval --3d` scores.
#[derive(Clone, Debug)]
pub struct Options3d {
    /// tapnet's scaling of the prediction (the paper's protocol always uses the median).
    pub scaling: Scaling,
    /// Where 3D positions come from.
    pub lifting: Lifting,
}

impl Default for Options3d {
    fn default() -> Self {
        Options3d {
            scaling: Scaling::Median,
            lifting: Lifting::Tracker,
        }
    }
}

/// How a video's ground truth reached the query cameras.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Camera {
    /// With the dataset's per-frame cameras.
    Extrinsics,
    /// Camera-frame ground truth without cameras: taken as a static camera.
    AssumedStatic,
}

/// One video's ground truth for its queries, in each query's query-frame camera.
#[derive(Clone, Debug)]
pub struct Truth3d {
    /// `[n, T, 3]` metres, query camera.
    pub xyz: Array3<f32>,
    /// `[n, T]` the point's depth in frame t's own camera (the thresholds' depth).
    pub depth: Array2<f32>,
    /// `[n, T]` ground-truth occlusion.
    pub occluded: Array2<bool>,
    /// `[fx, fy, cx, cy]` at the evaluation resolution.
    pub intrinsics: [f64; 4],
    /// How the cameras were handled.
    pub camera: Camera,
}

/// A rigid world-to-camera transform in float64 (rotation rows, translation).
#[derive(Clone, Copy, Debug)]
struct Rigid {
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl Rigid {
    const IDENTITY: Rigid = Rigid {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };

    /// From a row-major 4x4; refused unless it is a rotation and a translation.
    fn from_4x4(m: &[[f32; 4]; 4], video: &Video, frame: usize) -> Result<Rigid> {
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| f64::from(m[i][j])));
        let t: [f64; 3] = std::array::from_fn(|i| f64::from(m[i][3]));
        let bad = |why: &str| {
            Error::Invalid(format!(
                "video `{}`: extrinsics_w2c[{frame}] is not a rigid camera pose ({why})",
                video.name
            ))
        };
        if m.iter().flatten().any(|x| !x.is_finite()) {
            return Err(bad("not finite"));
        }
        if m[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(bad("last row is not 0 0 0 1"));
        }
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (dot - want).abs() > 1e-3 {
                    return Err(bad("its rotation is not orthonormal"));
                }
            }
        }
        Ok(Rigid { r, t })
    }

    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| {
            self.r[i][0] * p[0] + self.r[i][1] * p[1] + self.r[i][2] * p[2] + self.t[i]
        })
    }

    /// `self^-1 p` (`R^T (p - t)`).
    fn apply_inverse(&self, p: [f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.t[0], p[1] - self.t[1], p[2] - self.t[2]];
        std::array::from_fn(|i| self.r[0][i] * d[0] + self.r[1][i] * d[1] + self.r[2][i] * d[2])
    }
}

/// The dataset's cameras and the frame of its 3D ground truth.
struct Cameras {
    frame: PointsFrame,
    /// World-to-camera per frame (identity for an assumed static camera).
    w2c: Vec<Rigid>,
    camera: Camera,
}

impl Cameras {
    fn of(video: &Video) -> Result<Cameras> {
        let frame = video
            .points_3d_frame
            .ok_or_else(|| no_truth(video, "points_3d_frame"))?;
        let t = video.num_frames();
        match (&video.extrinsics_w2c, frame) {
            (Some(e), _) => Ok(Cameras {
                frame,
                w2c: e
                    .iter()
                    .enumerate()
                    .map(|(j, m)| Rigid::from_4x4(m, video, j))
                    .collect::<Result<_>>()?,
                camera: Camera::Extrinsics,
            }),
            (None, PointsFrame::Camera) => Ok(Cameras {
                frame,
                w2c: vec![Rigid::IDENTITY; t],
                camera: Camera::AssumedStatic,
            }),
            (None, PointsFrame::World) => Err(no_truth(video, "extrinsics_w2c")),
        }
    }

    /// A ground-truth point of frame `t` in frame `t`'s camera.
    fn in_own_camera(&self, p: [f64; 3], t: usize) -> [f64; 3] {
        match self.frame {
            PointsFrame::Camera => p,
            PointsFrame::World => self.w2c[t].apply(p),
        }
    }

    /// A point in frame `t`'s camera, in frame `q`'s camera.
    fn camera_to_camera(&self, p: [f64; 3], t: usize, q: usize) -> [f64; 3] {
        if t == q {
            return p;
        }
        self.w2c[q].apply(self.w2c[t].apply_inverse(p))
    }
}

fn no_truth(video: &Video, field: &str) -> Error {
    Error::Invalid(format!(
        "eval --3d: video `{}` has no 3D ground truth (`{field}` is missing): 3D evaluation needs \
         a dataset with 3D tracks, intrinsics and cameras (TAP-Vid-3D clips, the synth preset)",
        video.name
    ))
}

/// Whether `video` carries what 3D evaluation needs; the error names the missing field.
pub fn check_truth(video: &Video) -> Result<()> {
    if video.tracks_3d.is_none() {
        return Err(no_truth(video, "tracks_3d"));
    }
    let k = video
        .intrinsics
        .as_ref()
        .ok_or_else(|| no_truth(video, "intrinsics"))?;
    if let Some((j, _)) = k.iter().enumerate().find(|(_, kj)| **kj != k[0]) {
        return Err(Error::Invalid(format!(
            "eval --3d: video `{}` has intrinsics that change over time (frame {j} differs from \
             frame 0); tapnet's 3D metrics take one camera per video",
            video.name
        )));
    }
    if k.first()
        .is_some_and(|k| k.iter().any(|v| !v.is_finite()) || k[0] <= 0.0 || k[1] <= 0.0)
    {
        return Err(Error::Invalid(format!(
            "eval --3d: video `{}` has intrinsics {:?}: focal lengths must be finite and positive",
            video.name, k[0]
        )));
    }
    Cameras::of(video).map(|_| ())
}

/// The queries `eval --3d` tracks on `video`: the dataset's own (TAP-Vid-3D: one per track, in
/// track order), else sampled with `mode`. The flag says which.
pub fn queries(video: &Video, mode: QueryMode) -> Result<(QuerySet, bool)> {
    match &video.queries_txy {
        Some(q) => {
            let n = video.num_tracks();
            if q.shape() != [n, 3] {
                return Err(Error::Invalid(format!(
                    "video `{}`: {} prescribed queries for {n} tracks",
                    video.name,
                    q.shape()[0]
                )));
            }
            let mut qp = Array2::<f32>::zeros((n, 3));
            for i in 0..n {
                let (t, x, y) = (q[[i, 0]], q[[i, 1]], q[[i, 2]]);
                if !(t.is_finite() && x.is_finite() && y.is_finite())
                    || t < 0.0
                    || t.round_ties_even() as usize >= video.num_frames()
                {
                    return Err(Error::Invalid(format!(
                        "video `{}`: query {i} (t {t}, x {x}, y {y}) is not a point of the video's \
                         {} frames",
                        video.name,
                        video.num_frames()
                    )));
                }
                qp[[i, 0]] = t;
                qp[[i, 1]] = y;
                qp[[i, 2]] = x;
            }
            Ok((
                QuerySet {
                    track: (0..n).collect(),
                    query_points: qp,
                },
                true,
            ))
        }
        None => Ok((
            metrics::sample_queries(video.occluded.view(), video.tracks.view(), mode)?,
            false,
        )),
    }
}

/// Each query's frame index.
fn query_frames(queries: &QuerySet) -> Vec<usize> {
    queries
        .query_points
        .outer_iter()
        .map(|r| r[0].round_ties_even().max(0.0) as usize)
        .collect()
}

/// The ground truth of `queries` on `video` in the query cameras (module docs).
pub fn truth(video: &Video, queries: &QuerySet) -> Result<Truth3d> {
    check_truth(video)?;
    let cams = Cameras::of(video)?;
    let gt = video.tracks_3d.as_ref().expect("checked");
    let k = video.intrinsics.as_ref().expect("checked")[0];
    let intrinsics = eval_intrinsics(k.map(f64::from), video.frames.size(), EVAL_RESOLUTION)?;
    let (n, t) = (queries.len(), video.num_frames());
    let qf = query_frames(queries);
    let mut xyz = Array3::<f32>::zeros((n, t, 3));
    let mut depth = Array2::<f32>::zeros((n, t));
    for (i, (&track, &q)) in queries.track.iter().zip(&qf).enumerate() {
        for j in 0..t {
            let p = [0, 1, 2].map(|c| f64::from(gt[[track, j, c]]));
            let own = cams.in_own_camera(p, j);
            let inq = cams.camera_to_camera(own, j, q);
            depth[[i, j]] = own[2] as f32;
            for c in 0..3 {
                xyz[[i, j, c]] = inq[c] as f32;
            }
        }
    }
    Ok(Truth3d {
        xyz,
        depth,
        occluded: queries.gather2(video.occluded.view())?,
        intrinsics,
        camera: cams.camera,
    })
}

/// Lifts predicted 2D tracks with the ground truth's depth, intrinsics and cameras (module
/// docs): `[n, T, 3]` in the query cameras; NaN where the true point has no positive depth.
pub fn lift_ground_truth_depth(
    video: &Video,
    queries: &QuerySet,
    tracks: ArrayView3<f32>,
) -> Result<Array3<f32>> {
    check_truth(video)?;
    let cams = Cameras::of(video)?;
    let gt = video.tracks_3d.as_ref().expect("checked");
    let k = video.intrinsics.as_ref().expect("checked")[0].map(f64::from);
    let (n, t) = (queries.len(), video.num_frames());
    check_tracks(&tracks, n, t)?;
    let qf = query_frames(queries);
    let mut out = Array3::<f32>::from_elem((n, t, 3), f32::NAN);
    for (i, (&track, &q)) in queries.track.iter().zip(&qf).enumerate() {
        for j in 0..t {
            let p = [0, 1, 2].map(|c| f64::from(gt[[track, j, c]]));
            let z = cams.in_own_camera(p, j)[2];
            let (x, y) = (f64::from(tracks[[i, j, 0]]), f64::from(tracks[[i, j, 1]]));
            if !(z > 0.0 && x.is_finite() && y.is_finite()) {
                continue;
            }
            let own = [(x - k[2]) / k[0] * z, (y - k[3]) / k[1] * z, z];
            let inq = cams.camera_to_camera(own, j, q);
            for c in 0..3 {
                out[[i, j, c]] = inq[c] as f32;
            }
        }
    }
    Ok(out)
}

fn check_tracks(tracks: &ArrayView3<f32>, n: usize, t: usize) -> Result<()> {
    if tracks.shape() != [n, t, 2] {
        return Err(Error::Invalid(format!(
            "2D tracks to lift have shape {:?}, expected [{n}, {t}, 2]",
            tracks.shape()
        )));
    }
    Ok(())
}

/// Lifts predicted 2D tracks with `net`'s pointmaps (module docs): `[n, T, 3]` in the query
/// cameras. `on_pair` is called after each decoded pair.
pub fn lift_pointmap(
    net: &Network,
    video: &Video,
    queries: &QuerySet,
    tracks: ArrayView3<f32>,
    on_pair: &mut dyn FnMut(),
) -> Result<Array3<f32>> {
    if !net.has_pointmap() {
        return Err(Error::Invalid(
            "lifting with the pointmap needs the network loaded with the pointmap graph".into(),
        ));
    }
    let (n, t) = (queries.len(), video.num_frames());
    check_tracks(&tracks, n, t)?;
    let qf = query_frames(queries);
    let (fw, fh) = video.frames.size();
    let (w, h) = net.input_size();
    let (wi, hi) = (w as usize, h as usize);
    // A raster-convention point of the frame -> the nearest network pixel.
    let pixel = |x: f32, y: f32| -> Option<usize> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let jx = (f64::from(x) * f64::from(w) / f64::from(fw) - 0.5).round();
        let jy = (f64::from(y) * f64::from(h) / f64::from(fh) - 0.5).round();
        let jx = jx.clamp(0.0, (wi - 1) as f64) as usize;
        let jy = jy.clamp(0.0, (hi - 1) as f64) as usize;
        Some(jy * wi + jx)
    };
    let source = std::path::Path::new(&video.name);
    let mut session = net.session()?;
    let tokens = (0..t)
        .map(|j| {
            let f = video.frames.get(j, source)?;
            net.encode_in(&mut session, &f)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut out = Array3::<f32>::from_elem((n, t, 3), f32::NAN);
    let mut frames: Vec<usize> = qf.clone();
    frames.sort_unstable();
    frames.dedup();
    for &q in &frames {
        let rows: Vec<usize> = (0..n).filter(|&i| qf[i] == q).collect();
        for j in (0..t).filter(|&j| j != q) {
            let pair = net.decode_in(&mut session, &tokens[q], &tokens[j])?;
            let pm = net.pointmap_in(&mut session, &tokens[q], &tokens[j], &pair)?;
            for &i in &rows {
                if let Some(p) = pixel(tracks[[i, j, 0]], tracks[[i, j, 1]]) {
                    for c in 0..3 {
                        out[[i, j, c]] = pm.pts3d2()[p * 3 + c];
                    }
                }
                // The query frame's own point: the latest pair's estimate.
                if let Some(p) = pixel(tracks[[i, q, 0]], tracks[[i, q, 1]]) {
                    for c in 0..3 {
                        out[[i, q, c]] = pm.pts3d1()[p * 3 + c];
                    }
                }
            }
            on_pair();
        }
    }
    Ok(out)
}

/// One video's (or a mean's) 3D scores under both protocols.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Scores3d {
    /// tapnet's `compute_tapvid3d_metrics` (depth-adaptive thresholds).
    pub tapnet: Metrics,
    /// The paper's: median scaling, thresholds 0.1 / 0.3 / 0.5 / 1.0 m.
    pub pointst3r: Metrics,
}

impl Scores3d {
    fn mean(all: &[&Scores3d]) -> Scores3d {
        let pick = |f: fn(&Scores3d) -> &Metrics| {
            metrics::mean(&all.iter().map(|s| f(s).clone()).collect::<Vec<_>>())
        };
        Scores3d {
            tapnet: pick(|s| &s.tapnet),
            pointst3r: pick(|s| &s.pointst3r),
        }
    }
}

/// Scores 3D tracks `xyz` (`[n, T, 3]`, query cameras) with occlusion `occluded` against
/// `truth`, optionally on the queries in `rows` only.
pub fn score(
    truth: &Truth3d,
    queries: &QuerySet,
    xyz: ArrayView3<f32>,
    occluded: ArrayView2<bool>,
    scaling: Scaling,
    rows: Option<&[usize]>,
) -> Result<Scores3d> {
    let (n, t) = truth.occluded.dim();
    if xyz.shape() != [n, t, 3] || occluded.shape() != [n, t] {
        return Err(Error::Invalid(format!(
            "3D predictions have shape {:?} / occlusion {:?}, expected [{n}, {t}, 3] / [{n}, {t}]",
            xyz.shape(),
            occluded.shape()
        )));
    }
    let sel3 = |a: ArrayView3<f32>| match rows {
        Some(r) => a.select(Axis(0), r),
        None => a.to_owned(),
    };
    let sel2 = |a: ArrayView2<f32>| match rows {
        Some(r) => a.select(Axis(0), r),
        None => a.to_owned(),
    };
    let selb = |a: ArrayView2<bool>| match rows {
        Some(r) => a.select(Axis(0), r),
        None => a.to_owned(),
    };
    let (gt, depth, gocc) = (
        sel3(truth.xyz.view()),
        sel2(truth.depth.view()),
        selb(truth.occluded.view()),
    );
    let (pxyz, pocc) = (sel3(xyz), selb(occluded));
    let qp = sel2(queries.query_points.view());
    // A subset of the queries is scored with the whole video's scale (a subset's own median
    // would move with which points it holds: far background points under a 2 % scale error
    // are 0.2 m off), so the splits score the same 3D tracks as the whole.
    let run = |scaling: Scaling, thresholds: &Thresholds3d| -> Result<Metrics> {
        let whole = match rows {
            Some(_) => video_scale(
                truth.occluded.view(),
                truth.xyz.view(),
                occluded,
                xyz,
                scaling,
                Some(queries.query_points.view()),
            )?,
            None => None,
        };
        let (pred, scaling) = match whole {
            Some(s) => (pxyz.mapv(|v| (f64::from(v) * s) as f32), Scaling::None),
            None => (pxyz.clone(), scaling),
        };
        tapvid3d_metrics_with_depth(
            gocc.view(),
            gt.view(),
            pocc.view(),
            pred.view(),
            truth.intrinsics,
            scaling,
            Some(qp.view()),
            thresholds,
            Some(depth.view()),
        )
    };
    Ok(Scores3d {
        tapnet: run(scaling, &Thresholds3d::DepthAdaptive)?,
        pointst3r: run(
            Scaling::Median,
            &Thresholds3d::Fixed(ST4RTRACK_THRESHOLDS.to_vec()),
        )?,
    })
}

/// The 3D positions of `pred` under `lifting` (`[n, T, 3]`, query cameras).
pub fn positions(
    lifting: &Lifting,
    tracker: &str,
    video: &Video,
    queries: &QuerySet,
    pred: &Prediction,
    on_pair: &mut dyn FnMut(),
) -> Result<Array3<f32>> {
    match lifting {
        Lifting::Tracker => pred.xyz.clone().ok_or_else(|| {
            Error::Invalid(format!(
                "tracker `{tracker}` gives no 3D positions: lift its 2D tracks (eval --lift \
                 gt-depth for the ground truth's depth, --lift pointmap for our network's)"
            ))
        }),
        Lifting::GroundTruthDepth => lift_ground_truth_depth(video, queries, pred.tracks.view()),
        Lifting::Pointmap(net) => lift_pointmap(net, video, queries, pred.tracks.view(), on_pair),
    }
}

/// One video's 3D report.
#[derive(Clone, Debug, Serialize)]
pub struct Video3d {
    pub camera: Camera,
    #[serde(flatten)]
    pub all: Scores3d,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dynamic: Option<Scores3d>,
    #[serde(rename = "static", skip_serializing_if = "Option::is_none")]
    pub static_: Option<Scores3d>,
}

/// A whole evaluation's 3D part.
#[derive(Clone, Debug, Serialize)]
pub struct Report3d {
    /// tapnet's scaling used.
    pub scaling: Scaling,
    /// Where the 3D positions came from (`tracker`, `gt-depth`, `pointmap`).
    pub lifting: &'static str,
    /// Plain mean over videos.
    pub mean: Scores3d,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dynamic: Option<Scores3d>,
    #[serde(rename = "static", skip_serializing_if = "Option::is_none")]
    pub static_: Option<Scores3d>,
}

impl Report3d {
    /// Means over `videos` (the splits over the videos that have them).
    pub fn from_videos(opts: &Options3d, videos: &[&Video3d]) -> Report3d {
        let all: Vec<&Scores3d> = videos.iter().map(|v| &v.all).collect();
        let split = |f: fn(&Video3d) -> Option<&Scores3d>| {
            let v: Vec<&Scores3d> = videos.iter().filter_map(|r| f(r)).collect();
            (!v.is_empty()).then(|| Scores3d::mean(&v))
        };
        Report3d {
            scaling: opts.scaling,
            lifting: opts.lifting.name(),
            mean: Scores3d::mean(&all),
            dynamic: split(|r| r.dynamic.as_ref()),
            static_: split(|r| r.static_.as_ref()),
        }
    }
}

/// Scores one video: all queries and, with dynamic labels, the dynamic and static ones.
pub fn score_video(
    video: &Video,
    queries: &QuerySet,
    xyz: ArrayView3<f32>,
    occluded: ArrayView2<bool>,
    scaling: Scaling,
) -> Result<Video3d> {
    let truth = truth(video, queries)?;
    let all = score(&truth, queries, xyz, occluded, scaling, None)?;
    let (mut dynamic, mut static_) = (None, None);
    if let Some(labels) = &video.dynamic {
        let (d, s): (Vec<usize>, Vec<usize>) =
            (0..queries.len()).partition(|&r| labels[queries.track[r]]);
        if !d.is_empty() {
            dynamic = Some(score(&truth, queries, xyz, occluded, scaling, Some(&d))?);
        }
        if !s.is_empty() {
            static_ = Some(score(&truth, queries, xyz, occluded, scaling, Some(&s))?);
        }
    }
    Ok(Video3d {
        camera: truth.camera,
        all,
        dynamic,
        static_,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Frames;
    use crate::io::Bytes;

    const K: [f32; 4] = [100.0, 110.0, 32.0, 24.0];

    /// World-to-camera at frame t: a rotation about y by 0.1 t rad, then a shift.
    fn w2c(t: usize) -> [[f32; 4]; 4] {
        let a = 0.1 * t as f32;
        let (c, s) = (a.cos(), a.sin());
        [
            [c, 0.0, s, 0.3 * t as f32],
            [0.0, 1.0, 0.0, -0.1 * t as f32],
            [-s, 0.0, c, 0.2],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    fn apply(m: &[[f32; 4]; 4], p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|r| m[r][0] * p[0] + m[r][1] * p[1] + m[r][2] * p[2] + m[r][3])
    }

    /// Two tracks over three frames of 64x48: track 0 a fixed world point, track 1 moving.
    fn world_video() -> Video {
        let (n, t) = (2, 3);
        let world = |i: usize, j: usize| -> [f32; 3] {
            if i == 0 {
                [0.2, -0.1, 5.0]
            } else {
                [0.1 * j as f32 - 0.3, 0.15, 4.0 + 0.2 * j as f32]
            }
        };
        let mut tracks_3d = Array3::<f32>::zeros((n, t, 3));
        let mut tracks = Array3::<f32>::zeros((n, t, 2));
        for i in 0..n {
            for j in 0..t {
                let p = world(i, j);
                let c = apply(&w2c(j), p);
                for k in 0..3 {
                    tracks_3d[[i, j, k]] = p[k];
                }
                tracks[[i, j, 0]] = K[0] * c[0] / c[2] + K[2];
                tracks[[i, j, 1]] = K[1] * c[1] / c[2] + K[3];
            }
        }
        Video {
            name: "w".into(),
            frames: Frames::Raw {
                data: Bytes::owned(vec![0; t * 64 * 48 * 3]),
                len: t,
                width: 64,
                height: 48,
            },
            tracks,
            occluded: Array2::from_elem((n, t), false),
            valid: None,
            tracks_3d: Some(tracks_3d),
            points_3d_frame: Some(PointsFrame::World),
            intrinsics: Some(vec![K; t]),
            extrinsics_w2c: Some((0..t).map(w2c).collect()),
            dynamic: Some(vec![false, true]),
            // Track 0 queried at frame 0, track 1 at frame 1 (t, x, y).
            queries_txy: None,
        }
    }

    fn close3(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
        (0..3).all(|k| (a[k] - b[k]).abs() <= tol)
    }

    fn at(a: &Array3<f32>, i: usize, j: usize) -> [f32; 3] {
        [a[[i, j, 0]], a[[i, j, 1]], a[[i, j, 2]]]
    }

    #[test]
    fn world_truth_reaches_each_query_camera() {
        let mut v = world_video();
        let q = v.tracks.clone();
        v.queries_txy = Some(
            Array2::from_shape_vec(
                (2, 3),
                vec![
                    0.0,
                    q[[0, 0, 0]],
                    q[[0, 0, 1]],
                    1.0,
                    q[[1, 1, 0]],
                    q[[1, 1, 1]],
                ],
            )
            .unwrap(),
        );
        let (qs, own) = queries(&v, QueryMode::First).unwrap();
        assert!(own);
        assert_eq!(qs.query_points[[1, 0]], 1.0);
        assert_eq!(qs.query_points[[1, 2]], q[[1, 1, 0]]);
        let tr = truth(&v, &qs).unwrap();
        assert_eq!(tr.camera, Camera::Extrinsics);
        let gt = v.tracks_3d.as_ref().unwrap();
        for j in 0..3 {
            // Query camera of track 0 is frame 0's, of track 1 frame 1's.
            assert!(close3(
                at(&tr.xyz, 0, j),
                apply(&w2c(0), at(gt, 0, j)),
                1e-5
            ));
            assert!(close3(
                at(&tr.xyz, 1, j),
                apply(&w2c(1), at(gt, 1, j)),
                1e-5
            ));
            // The thresholds' depth is the one frame j sees.
            for i in 0..2 {
                let own = apply(&w2c(j), at(gt, i, j));
                assert!((tr.depth[[i, j]] - own[2]).abs() < 1e-5);
            }
        }
        // 256 / min(64, 48) = 16 / 3.
        let s = 256.0 / 48.0;
        assert!((tr.intrinsics[0] - 100.0 * s).abs() < 1e-9);
    }

    #[test]
    fn ground_truth_2d_lifted_with_ground_truth_depth_is_the_truth() {
        let v = world_video();
        let (qs, own) = queries(&v, QueryMode::First).unwrap();
        assert!(!own);
        let tr = truth(&v, &qs).unwrap();
        let gt2d = qs.gather3(v.tracks.view()).unwrap();
        let lifted = lift_ground_truth_depth(&v, &qs, gt2d.view()).unwrap();
        for i in 0..2 {
            for j in 0..3 {
                assert!(
                    close3(at(&lifted, i, j), at(&tr.xyz, i, j), 1e-4),
                    "{i} {j}"
                );
            }
        }
        let occ = Array2::from_elem((2, 3), false);
        let r = score_video(&v, &qs, lifted.view(), occ.view(), Scaling::Median).unwrap();
        for m in [&r.all.tapnet, &r.all.pointst3r] {
            assert_eq!(m.get("average_pts_within_thresh"), Some(1.0));
            assert_eq!(m.get("average_jaccard"), Some(1.0));
            assert_eq!(m.get("occlusion_accuracy"), Some(1.0));
        }
        assert!(r.dynamic.is_some() && r.static_.is_some());
        // The static tracker lifted the same way: track 0 (a fixed world point) is seen by a
        // moving camera, so standing still in the image is wrong in 3D too.
        let stay = Array3::from_shape_fn((2, 3, 2), |(i, _, c)| gt2d[[i, 0, c]]);
        let l = lift_ground_truth_depth(&v, &qs, stay.view()).unwrap();
        assert!(!close3(at(&l, 0, 2), at(&tr.xyz, 0, 2), 0.05));
        assert!(close3(at(&l, 0, 0), at(&tr.xyz, 0, 0), 1e-4));
    }

    #[test]
    fn camera_frame_truth_with_and_without_cameras() {
        // The same scene as TAP-Vid-3D stores it: each frame's points in its own camera.
        let mut v = world_video();
        let world = v.tracks_3d.clone().unwrap();
        let mut cam = world.clone();
        for i in 0..2 {
            for j in 0..3 {
                let c = apply(&w2c(j), at(&world, i, j));
                for k in 0..3 {
                    cam[[i, j, k]] = c[k];
                }
            }
        }
        v.tracks_3d = Some(cam.clone());
        v.points_3d_frame = Some(PointsFrame::Camera);
        let (qs, _) = queries(&v, QueryMode::First).unwrap();
        let with = truth(&v, &qs).unwrap();
        // X_q = E_q E_t^-1 X_t = E_q X_w (the query frame is 0 for both tracks).
        for i in 0..2 {
            for j in 0..3 {
                let want = apply(&w2c(0), at(&world, i, j));
                assert!(close3(at(&with.xyz, i, j), want, 1e-5));
                assert!((with.depth[[i, j]] - cam[[i, j, 2]]).abs() < 1e-6);
            }
        }
        v.extrinsics_w2c = None;
        let without = truth(&v, &qs).unwrap();
        assert_eq!(without.camera, Camera::AssumedStatic);
        assert_eq!(without.xyz, cam);
    }

    #[test]
    fn missing_or_broken_truth_is_refused_by_field() {
        let mut v = world_video();
        v.extrinsics_w2c.as_mut().unwrap()[1][0][0] = 2.0;
        let e = check_truth(&v).unwrap_err().to_string();
        assert!(
            e.contains("extrinsics_w2c[1]") && e.contains("rigid"),
            "{e}"
        );
        v.extrinsics_w2c = None;
        let e = check_truth(&v).unwrap_err().to_string();
        assert!(e.contains("`extrinsics_w2c`") && e.contains("`w`"), "{e}");
        let mut v = world_video();
        v.intrinsics.as_mut().unwrap()[2][0] = 90.0;
        let e = check_truth(&v).unwrap_err().to_string();
        assert!(e.contains("frame 2"), "{e}");
        let mut v = world_video();
        v.tracks_3d = None;
        let e = check_truth(&v).unwrap_err().to_string();
        assert!(
            e.contains("`tracks_3d`") && e.contains("no 3D ground truth"),
            "{e}"
        );
        let e = positions(
            &Lifting::Tracker,
            "static",
            &world_video(),
            &queries(&world_video(), QueryMode::First).unwrap().0,
            &Prediction {
                tracks: Array3::zeros((2, 3, 2)),
                occluded: Array2::from_elem((2, 3), false),
                xyz: None,
            },
            &mut || {},
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("--lift"), "{e}");
    }

    #[test]
    fn paper_protocol_by_hand() {
        // One track at depth 2 seen in 4 frames, predicted at half scale (median scaling
        // undoes it) and, after scaling, 0.2 m off in x at frames 2 and 3 and 0.6 m at frame 3
        // of a second track. Fixed thresholds 0.1 / 0.3 / 0.5 / 1.0 m.
        let gt = Array3::from_shape_fn((2, 4, 3), |(i, _, k)| [0.0, 0.0, 2.0 + i as f32][k]);
        let mut pred = gt.mapv(|x| x * 0.5);
        pred[[0, 2, 0]] = 0.1; // 0.2 after scaling
        pred[[0, 3, 0]] = 0.1;
        pred[[1, 3, 0]] = 0.3; // 0.6 after scaling
        let truth = Truth3d {
            xyz: gt.clone(),
            depth: Array2::from_shape_fn((2, 4), |(i, _)| 2.0 + i as f32),
            occluded: Array2::from_elem((2, 4), false),
            intrinsics: [100.0, 100.0, 0.0, 0.0],
            camera: Camera::Extrinsics,
        };
        let qs = QuerySet {
            track: vec![0, 1],
            query_points: Array2::zeros((2, 3)),
        };
        let occ = Array2::from_elem((2, 4), false);
        let s = score(&truth, &qs, pred.view(), occ.view(), Scaling::Median, None).unwrap();
        // Norms: gt {2 x4, 3 x4} and pred {1, 1, ~1.005, ~1.005, 1.5, 1.5, 1.5, ~1.53}: both
        // medians are the mean of the 4th and 5th smallest, 2.5 and 1.25: s = 2 exactly.
        // Within 0.1: 8 - 3 = 5 of 8; 0.3: 7; 0.5: 7; 1.0: 8.
        let p = &s.pointst3r;
        assert_eq!(p.get("pts_within_0.1m"), Some(5.0 / 8.0));
        assert_eq!(p.get("pts_within_0.3m"), Some(7.0 / 8.0));
        assert_eq!(p.get("pts_within_0.5m"), Some(7.0 / 8.0));
        assert_eq!(p.get("pts_within_1m"), Some(1.0));
        assert_eq!(
            p.get("average_pts_within_thresh"),
            Some((5.0 + 7.0 + 7.0 + 8.0) / 32.0)
        );
        // tapnet's depth-adaptive thresholds at 100 px focal: 0.02 d at depth 2, 0.03 d at
        // depth 3; the 0.2 misses are within 16 px (0.32) only, the 0.6 one nowhere (0.48).
        let t = &s.tapnet;
        assert_eq!(t.get("pts_within_1"), Some(5.0 / 8.0));
        assert_eq!(t.get("pts_within_8"), Some(5.0 / 8.0));
        assert_eq!(t.get("pts_within_16"), Some(7.0 / 8.0));
        // Only the queries in `rows`.
        let s1 = score(
            &truth,
            &qs,
            pred.view(),
            occ.view(),
            Scaling::Median,
            Some(&[1]),
        )
        .unwrap();
        assert_eq!(s1.pointst3r.get("pts_within_0.5m"), Some(3.0 / 4.0));
    }

    #[test]
    fn splits_use_the_whole_videos_scale() {
        // Track 0 predicted at half its depth 2, track 1 at a quarter of its depth 4: the
        // video's median scale is 3 / 1 = 3, so track 0 lands 1 m off (its own median would
        // have made it exact) and track 1 1 m off the other way.
        let gt = Array3::from_shape_fn((2, 2, 3), |(i, _, k)| [0.0, 0.0, [2.0, 4.0][i]][k]);
        let pred = Array3::from_shape_fn((2, 2, 3), |(_, _, k)| [0.0, 0.0, 1.0][k]);
        let truth = Truth3d {
            xyz: gt,
            depth: Array2::from_shape_fn((2, 2), |(i, _)| [2.0, 4.0][i]),
            occluded: Array2::from_elem((2, 2), false),
            intrinsics: [100.0, 100.0, 0.0, 0.0],
            camera: Camera::Extrinsics,
        };
        let qs = QuerySet {
            track: vec![0, 1],
            query_points: Array2::zeros((2, 3)),
        };
        let occ = Array2::from_elem((2, 2), false);
        let part = score(
            &truth,
            &qs,
            pred.view(),
            occ.view(),
            Scaling::Median,
            Some(&[0]),
        )
        .unwrap();
        assert_eq!(part.pointst3r.get("pts_within_1m"), Some(0.0));
        assert_eq!(part.pointst3r.get("average_pts_within_thresh"), Some(0.0));
        // Per-track scaling is the same either way: exact.
        let per = score(
            &truth,
            &qs,
            pred.view(),
            occ.view(),
            Scaling::PerTrajectory,
            Some(&[0]),
        )
        .unwrap();
        assert_eq!(per.tapnet.get("average_pts_within_thresh"), Some(1.0));
    }
}
