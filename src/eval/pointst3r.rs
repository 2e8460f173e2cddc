//! The PointSt3R paper's own 2D evaluation (`eval --protocol pointst3r`), following its
//! scripts (`pointst3r_davis_eval.py` and its siblings) step by step, so that the official
//! checkpoint reproduces the paper's tables on this runtime.
//!
//! Where it differs from tapnet's protocol (the default, [`super::evaluate`]):
//! * Coordinates: the ground truth is scaled by `(W - 1, H - 1)` (normalised 1.0 is the centre
//!   of the last pixel, not its far edge), a point maps to the network as `x * W_in / W` and a
//!   matched network pixel `j` back as `j * W / W_in` (no half-pixel shift;
//!   [`PixelConvention::PointSt3R`]); distances are measured after scaling both by
//!   `256 / W_in`, `256 / H_in` (tapnet: 256x256 from raster coordinates).
//! * Queries: every track is queried at its first visible frame (`argmax` of its validity,
//!   so a never-visible track is queried at frame 0, at its frame-0 annotation) and tracked
//!   forward only; frames where the ground truth is invalid are skipped.
//! * The position metric `d_avg` is tapnet's `delta_avg` over frames after the query frame
//!   where the point is visible (per video, pooled over points, then the mean over videos);
//!   there is no Jaccard.
//! * Visibility (models with a visibility head): the script fills a `[T, N]` table from the
//!   visibility head at the query pixel (`int()`-truncated), first for every track from the
//!   frame-0 pairs at its frame-0 annotation, then, for tracks first visible later, from the
//!   pairs with their query frame on the later frames where they are valid; frame 0, the
//!   query frames and earlier frames of later tracks keep "occluded". `vis_acc` is the share
//!   of all `N x T` entries equal to the ground truth (the query frame included, so a
//!   perfect model does not reach 100), `vis_acc_pos` / `vis_acc_neg` the same over the
//!   visible / occluded entries. tapnet's occlusion accuracy counts only evaluated frames.

use std::path::PathBuf;

use ndarray::{Array2, Array3};
use serde::Serialize;

use crate::data::{Dataset, Video};
use crate::error::{Error, Result};
use crate::metrics::tapvid::TAPVID_THRESHOLDS;
use crate::metrics::EVAL_RESOLUTION;
use crate::tracker::{ModelTracker, PixelConvention, Query};

/// The paper's metrics for one video (or their mean), x100.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PaperMetrics {
    /// Mean over the thresholds of `pts_within`.
    pub d_avg: f64,
    /// Share of visible points (after the query frame) within 1, 2, 4, 8, 16 pixels at 256.
    pub pts_within: [f64; 5],
    /// Share of all (point, frame) entries whose visibility matches the ground truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vis_acc: Option<f64>,
    /// The same over visible entries.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vis_acc_pos: Option<f64>,
    /// The same over occluded entries (none when the video has no occluded entry).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vis_acc_neg: Option<f64>,
}

/// One video's scores.
#[derive(Clone, Debug, Serialize)]
pub struct PaperVideoReport {
    pub name: String,
    pub num_tracks: usize,
    pub metrics: PaperMetrics,
}

/// A whole run under the paper's protocol.
#[derive(Clone, Debug, Serialize)]
pub struct PaperReport {
    pub dataset: PathBuf,
    pub tracker: String,
    pub protocol: &'static str,
    pub videos: Vec<PaperVideoReport>,
    /// Means over videos (`vis_acc_neg` over the videos that have occluded entries).
    pub mean: PaperMetrics,
}

/// The queries the scripts track for one video.
#[derive(Clone, Debug, PartialEq)]
pub struct PaperQueries {
    /// Per track: its first visible frame (0 when it is never visible).
    pub first: Vec<usize>,
    /// Every track with a frame-0 annotation at frame 0 (there, clamped into the frame), then
    /// the tracks first visible later at their first visible frame; pixel-centre coordinates
    /// of the stored frames (`normalised * (W - 1)`).
    pub queries: Vec<Query>,
    /// Per track: the index in `queries` of its frame-0 query (none when the dataset gives no
    /// position for an occluded point at frame 0: its frame-0 entries stay "occluded").
    pub at_zero: Vec<Option<usize>>,
    /// Per track: the index in `queries` of its later query, if it has one.
    pub later: Vec<Option<usize>>,
}

/// A point of `video` in the scripts' coordinates: `normalised * (W - 1, H - 1)`.
fn centre_xy(video: &Video, i: usize, t: usize) -> (f32, f32) {
    let (w, h) = video.frames.size();
    let (w, h) = (w as f32, h as f32);
    let x = video.tracks[[i, t, 0]] / w * (w - 1.0);
    let y = video.tracks[[i, t, 1]] / h * (h - 1.0);
    (x, y)
}

/// The scripts' query set for `video`.
pub fn paper_queries(video: &Video) -> Result<PaperQueries> {
    let (n, t) = (video.num_tracks(), video.num_frames());
    let (w, h) = video.frames.size();
    let mut first = Vec::with_capacity(n);
    let mut queries = Vec::with_capacity(n);
    let mut at_zero = vec![None; n];
    for (i, slot) in at_zero.iter_mut().enumerate() {
        first.push((0..t).find(|&k| !video.occluded[[i, k]]).unwrap_or(0));
        let (x, y) = centre_xy(video, i, 0);
        if !(x.is_finite() && y.is_finite()) {
            // Only an occluded point may lack a position (the readers check it); the scripts
            // would fail on it.
            continue;
        }
        // An occluded point's annotation may lie outside the frame; the scripts index the
        // visibility map with it, which only works inside.
        *slot = Some(queries.len());
        queries.push(Query {
            t: 0,
            x: x.clamp(0.0, (w - 1) as f32),
            y: y.clamp(0.0, (h - 1) as f32),
        });
    }
    let mut later = vec![None; n];
    for i in 0..n {
        if first[i] > 0 {
            let (x, y) = centre_xy(video, i, first[i]);
            later[i] = Some(queries.len());
            queries.push(Query {
                t: first[i],
                x: x.clamp(0.0, (w - 1) as f32),
                y: y.clamp(0.0, (h - 1) as f32),
            });
        }
    }
    Ok(PaperQueries {
        first,
        queries,
        at_zero,
        later,
    })
}

/// What the scripts keep of the tracker's output: `[N, T, 2]` predicted positions (pixel
/// centres of the stored frames; zero where the script predicts nothing) and the `[N, T]`
/// visibility table (module docs). `point(q, t)` is the tracker's (x, y, visible) for query
/// `q` of [`PaperQueries::queries`] in frame `t`.
pub fn assemble(
    video: &Video,
    pq: &PaperQueries,
    mut point: impl FnMut(usize, usize) -> (f32, f32, bool),
) -> (Array3<f32>, Array2<bool>) {
    let (n, t) = (video.num_tracks(), video.num_frames());
    let mut xy = Array3::zeros((n, t, 2));
    let mut vis = Array2::from_elem((n, t), false);
    for i in 0..n {
        let valid = |k: usize| !video.occluded[[i, k]];
        if let Some(q) = pq.at_zero[i] {
            for k in 1..t {
                let (x, y, v) = point(q, k);
                vis[[i, k]] = v;
                if pq.first[i] == 0 && valid(k) {
                    xy[[i, k, 0]] = x;
                    xy[[i, k, 1]] = y;
                }
            }
        }
        if let Some(q) = pq.later[i] {
            for k in pq.first[i] + 1..t {
                if valid(k) {
                    let (x, y, v) = point(q, k);
                    vis[[i, k]] = v;
                    xy[[i, k, 0]] = x;
                    xy[[i, k, 1]] = y;
                }
            }
        }
    }
    (xy, vis)
}

/// The scripts' scores of one video: `pred` `[N, T, 2]` in pixel centres of the stored frames,
/// `vis` the visibility table (None: a model without a visibility head).
pub fn score(
    video: &Video,
    first: &[usize],
    pred: &Array3<f32>,
    vis: Option<&Array2<bool>>,
) -> PaperMetrics {
    let (n, t) = (video.num_tracks(), video.num_frames());
    let (w, h) = video.frames.size();
    // Both go to 256 x 256 as the scripts do: centre coordinates times 256 / W.
    let (sx, sy) = (
        f64::from(EVAL_RESOLUTION) / f64::from(w),
        f64::from(EVAL_RESOLUTION) / f64::from(h),
    );
    let mut pts_within = [0f64; 5];
    for (d, &thr) in TAPVID_THRESHOLDS.iter().enumerate() {
        let thr = f64::from(thr);
        let (mut correct, mut total) = (0usize, 0usize);
        for i in 0..n {
            for k in first[i] + 1..t {
                if video.occluded[[i, k]] {
                    continue;
                }
                total += 1;
                let (gx, gy) = centre_xy(video, i, k);
                let dx = (f64::from(gx) - f64::from(pred[[i, k, 0]])) * sx;
                let dy = (f64::from(gy) - f64::from(pred[[i, k, 1]])) * sy;
                correct += usize::from((dx * dx + dy * dy).sqrt() < thr);
            }
        }
        // As the scripts: a video with nothing to score gives NaN.
        pts_within[d] = correct as f64 / total as f64 * 100.0;
    }
    let d_avg = pts_within.iter().sum::<f64>() / pts_within.len() as f64;
    let mut m = PaperMetrics {
        d_avg,
        pts_within,
        ..Default::default()
    };
    if let Some(vis) = vis {
        let (mut same, mut pos, mut pos_same, mut neg, mut neg_same) = (0, 0, 0, 0, 0);
        for i in 0..n {
            for k in 0..t {
                let g = !video.occluded[[i, k]];
                let ok = vis[[i, k]] == g;
                same += usize::from(ok);
                if g {
                    pos += 1;
                    pos_same += usize::from(ok);
                } else {
                    neg += 1;
                    neg_same += usize::from(ok);
                }
            }
        }
        let pct = |a: usize, b: usize| a as f64 / b as f64 * 100.0;
        m.vis_acc = Some(pct(same, n * t));
        m.vis_acc_pos = Some(pct(pos_same, pos));
        m.vis_acc_neg = (neg > 0).then(|| pct(neg_same, neg));
    }
    m
}

fn mean(v: &[&PaperMetrics]) -> PaperMetrics {
    let k = v.len() as f64;
    let avg = |f: &dyn Fn(&PaperMetrics) -> f64| v.iter().map(|m| f(m)).sum::<f64>() / k;
    let opt = |f: &dyn Fn(&PaperMetrics) -> Option<f64>| {
        let xs: Vec<f64> = v.iter().filter_map(|m| f(m)).collect();
        (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
    };
    let mut pts_within = [0f64; 5];
    for (d, p) in pts_within.iter_mut().enumerate() {
        *p = avg(&|m| m.pts_within[d]);
    }
    PaperMetrics {
        d_avg: avg(&|m| m.d_avg),
        pts_within,
        vis_acc: opt(&|m| m.vis_acc),
        vis_acc_pos: opt(&|m| m.vis_acc_pos),
        vis_acc_neg: opt(&|m| m.vis_acc_neg),
    }
}

/// Runs `tracker` over `dataset` under the paper's protocol (module docs). The tracker's
/// coordinate convention is switched to [`PixelConvention::PointSt3R`] for the run.
pub fn evaluate(
    dataset: &dyn Dataset,
    tracker: &mut ModelTracker,
    progress: &mut dyn FnMut(&str),
) -> Result<PaperReport> {
    if dataset.is_empty() {
        return Err(Error::format(dataset.path(), "the dataset holds no videos"));
    }
    let saved = tracker.options().convention;
    tracker.options_mut().convention = PixelConvention::PointSt3R;
    let result = run(dataset, tracker, progress);
    tracker.options_mut().convention = saved;
    result
}

fn run(
    dataset: &dyn Dataset,
    tracker: &ModelTracker,
    progress: &mut dyn FnMut(&str),
) -> Result<PaperReport> {
    let with_vis = tracker.network().bundle().manifest().has_vis;
    let mut videos = Vec::with_capacity(dataset.len());
    for v in 0..dataset.len() {
        let video = dataset.video(v)?;
        let source = std::path::Path::new(&video.name);
        let frames = (0..video.num_frames())
            .map(|t| video.frames.get(t, source))
            .collect::<Result<Vec<_>>>()?;
        let pq = paper_queries(&video)?;
        let tracks = tracker.track(&frames, &pq.queries)?;
        let (pred, vis) = assemble(&video, &pq, |q, t| {
            let p = tracks.get(q, t);
            (p.x, p.y, p.visible)
        });
        let metrics = score(&video, &pq.first, &pred, with_vis.then_some(&vis));
        progress(&video.name);
        videos.push(PaperVideoReport {
            name: video.name.clone(),
            num_tracks: video.num_tracks(),
            metrics,
        });
    }
    let mean = mean(&videos.iter().map(|v| &v.metrics).collect::<Vec<_>>());
    Ok(PaperReport {
        dataset: dataset.path().to_path_buf(),
        tracker: format!("model {}", tracker.network().bundle().manifest().name),
        protocol: "pointst3r",
        videos,
        mean,
    })
}

impl PaperReport {
    /// A plain-text table: one row per video, then the mean (values x100).
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let width = self
            .videos
            .iter()
            .map(|v| v.name.len())
            .max()
            .unwrap_or(5)
            .max(5);
        let cell = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:width$}  {:>7}  {:>7}  {:>11}  {:>11}   (PointSt3R protocol)",
            "video", "d_avg", "vis_acc", "vis_acc_pos", "vis_acc_neg"
        );
        let mut row = |name: &str, m: &PaperMetrics| {
            let _ = writeln!(
                s,
                "{name:width$}  {:>7}  {:>7}  {:>11}  {:>11}",
                cell(Some(m.d_avg)),
                cell(m.vis_acc),
                cell(m.vis_acc_pos),
                cell(m.vis_acc_neg)
            );
        };
        for v in &self.videos {
            row(&v.name, &v.metrics);
        }
        row("mean", &self.mean);
        s
    }

    /// The report as JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("the report serialises") + "\n"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Frames;
    use crate::io::Bytes;

    /// A `w x h` video of `t` black frames with the given raster tracks and occlusion.
    fn video(w: u32, h: u32, tracks: Vec<f32>, occluded: Vec<bool>, n: usize, t: usize) -> Video {
        Video {
            name: "v".into(),
            frames: Frames::Raw {
                data: Bytes::owned(vec![0; (w * h * 3) as usize * t]),
                len: t,
                width: w,
                height: h,
            },
            tracks: Array3::from_shape_vec((n, t, 2), tracks).unwrap(),
            occluded: Array2::from_shape_vec((n, t), occluded).unwrap(),
            valid: None,
            tracks_3d: None,
            points_3d_frame: None,
            intrinsics: None,
            extrinsics_w2c: None,
            dynamic: None,
            queries_txy: None,
        }
    }

    fn close(a: f32, b: f32) -> bool {
        (a - b).abs() < 1e-4
    }

    #[test]
    fn queries_follow_the_script() {
        // 257 x 129: (W - 1) / W scaling is visible. Track 0 visible from frame 0, track 1 from
        // frame 2, track 2 never.
        #[rustfmt::skip]
        let tracks = vec![
            257.0, 129.0,  10.0, 10.0,  20.0, 20.0,
            -5.0, 300.0,   0.0, 0.0,   128.5, 64.5,
            1.0, 1.0,      2.0, 2.0,   3.0, 3.0,
        ];
        let occ = vec![false, false, true, true, true, false, true, true, true];
        let v = video(257, 129, tracks, occ, 3, 3);
        let pq = paper_queries(&v).unwrap();
        assert_eq!(pq.first, [0, 2, 0]);
        assert_eq!(pq.later, [None, Some(3), None]);
        assert_eq!(pq.at_zero, [Some(0), Some(1), Some(2)]);
        // Normalised 1.0 (x = W) is the last pixel's centre, W - 1; outside points are clamped.
        assert_eq!((pq.queries[0].x, pq.queries[0].y), (256.0, 128.0));
        assert_eq!((pq.queries[1].x, pq.queries[1].y), (0.0, 128.0));
        assert_eq!(pq.queries[3].t, 2);
        assert_eq!(pq.queries[3].x, 128.5 / 257.0 * 256.0);
        assert_eq!(pq.queries[3].y, 64.5 / 129.0 * 128.0);
        assert_eq!(pq.queries.len(), 4);
        // An occluded point without a position at frame 0 gets no frame-0 query.
        let mut v = v;
        v.tracks[[1, 0, 0]] = f32::NAN;
        let pq = paper_queries(&v).unwrap();
        assert_eq!(pq.at_zero, [Some(0), None, Some(1)]);
        assert_eq!(pq.later, [None, Some(2), None]);
        // Visible only for query 1 (track 2 at frame 0): track 1 keeps "occluded" everywhere
        // (no frame-0 query; its query frame is the last one).
        let (_, vis) = assemble(&v, &pq, |q, _| (0.0, 0.0, q == 1));
        assert_eq!(vis.row(1).to_vec(), [false, false, false]);
        assert_eq!(vis.row(2).to_vec(), [false, true, true]);
    }

    #[test]
    fn visibility_table_and_scores_by_hand() {
        // W = H = 256 keeps 256-space = pixel centres (x 255/256 for the ground truth). Two
        // tracks, 4 frames: track 0 visible in 0, 1, 3 (occluded in 2); track 1 first visible
        // at frame 1, then at 2 and 3.
        let g = |x: f32| x / 255.0 * 256.0; // raster value whose centre coordinate is x
        #[rustfmt::skip]
        let tracks = vec![
            g(10.0), g(10.0),  g(20.0), g(20.0),  g(30.0), g(30.0),  g(40.0), g(40.0),
            g(50.0), g(50.0),  g(60.0), g(60.0),  g(70.0), g(70.0),  g(80.0), g(80.0),
        ];
        let occ = vec![false, false, true, false, true, false, false, false];
        let v = video(256, 256, tracks, occ, 2, 4);
        let pq = paper_queries(&v).unwrap();
        assert_eq!(pq.first, [0, 1]);
        // The tracker's answers: query 0 (track 0 at frame 0), query 1 (track 1 at frame 0),
        // query 2 (track 1 at frame 1). Each frame's prediction is off by `err` pixels in x.
        let answer = |q: usize, t: usize| -> (f32, f32, bool) {
            let err = [
                [0.0, 0.5, 0.0, 3.0],
                [9.0, 9.0, 9.0, 9.0],
                [0.0, 0.0, 1.5, 20.0],
            ][q][t];
            let gt = |i: usize| centre_xy(&v, i, t);
            let i = if q == 0 { 0 } else { 1 };
            let (x, y) = gt(i);
            (x + err, y, q != 1)
        };
        let (pred, vis) = assemble(&v, &pq, answer);
        // Track 0: frames 1..3 from query 0 (positions only where valid: frame 2 stays 0).
        assert!(close(pred[[0, 1, 0]], 20.5));
        assert_eq!(pred[[0, 2, 0]], 0.0);
        // Track 1: frames 2, 3 from its later query; frame 1 (its query frame) from query 1.
        assert_eq!(pred[[1, 1, 0]], 0.0);
        assert!(close(pred[[1, 2, 0]], 71.5));
        let want_vis = [[false, true, true, true], [false, false, true, true]];
        for i in 0..2 {
            for t in 0..4 {
                assert_eq!(vis[[i, t]], want_vis[i][t], "vis[{i}, {t}]");
            }
        }
        let m = score(&v, &pq.first, &pred, Some(&vis));
        // Scored: track 0 frames 1 (0.5 px) and 3 (3 px); track 1 frames 2 (1.5) and 3 (20).
        // Within 1: 1 of 4; 2: 2; 4: 3; 8: 3; 16: 3.
        assert_eq!(m.pts_within, [25.0, 50.0, 75.0, 75.0, 75.0]);
        assert_eq!(m.d_avg, 60.0);
        // Visibility: gt [[1,1,0,1],[0,1,1,1]] vs the table: track 0 right at 1, 3; track 1
        // right at 0, 2, 3: 5 of 8. Visible entries: 6, right 4; occluded: 2, right 1.
        assert_eq!(m.vis_acc, Some(62.5));
        assert_eq!(m.vis_acc_pos, Some(4.0 / 6.0 * 100.0));
        assert_eq!(m.vis_acc_neg, Some(50.0));
        assert_eq!(score(&v, &pq.first, &pred, None).vis_acc, None);
        let both = mean(&[&m, &PaperMetrics::default()]);
        assert_eq!(both.d_avg, 30.0);
        assert_eq!(both.vis_acc, Some(62.5));
    }
}
