//! Evaluation: run a tracker (or read a tracker's predictions) on a dataset and score it with
//! tapnet's TAP-Vid metrics, per video and as the plain mean over videos.
//!
//! Queries are sampled from the ground truth as tapnet samples them ([`QueryMode`]). Predictions
//! and ground truth are brought to 256x256 by pure scaling before scoring (tapnet's convention,
//! see [`crate::metrics`]). Where the dataset labels tracks static or dynamic, the same metrics
//! are also computed over the dynamic and the static queries of each video; those split means
//! average over the videos that have at least one query of that kind.
//!
//! # Predictions file
//! An `.npz` holding, for each video `<name>` (list-style pickles name theirs `video_0`, ...):
//! * `<name>/query_points` float32 `[n, 3]`: (t, y, x), with t a frame index and (x, y)
//!   normalised (divided by the frame's width and height); rows in tapnet's query order for
//!   the chosen mode (`first`: tracks visible at least once, in dataset order; `strided`: for
//!   t = 0, 5, 10, ... the tracks visible at t, in dataset order). A file whose queries differ
//!   from the dataset's is refused.
//! * `<name>/tracks` float32 `[n, T, 2]`: predicted (x, y), normalised, raster convention
//!   ((0, 0) is the top-left corner of the top-left pixel).
//! * `<name>/occluded` bool `[n, T]`: predicted occlusion.
//! * `<name>/tracks_3d` float32 `[n, T, 3]`, optional (written by `eval --3d`): 3D positions in
//!   each query's query-frame camera ([`three_d`]); NaN where a point has no 3D estimate.
//!
//! # Sharding
//! [`Shard`] `K/N` is videos K, K+N, K+2N, ... of the dataset's order: `N` independent jobs (a
//! Slurm array, Dask or Ray tasks) each evaluate one shard and write its predictions file;
//! [`MergedPredictions`] then scores any set of files that together hold every video exactly
//! once (missing, duplicated and unknown videos are refused, by name).

mod model;
pub mod pointst3r;
pub mod three_d;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, ArrayView2, Axis};
use serde::Serialize;

use crate::data::{Dataset, Video};
use crate::error::{Error, Result};
use crate::io::npz::{NpzReader, NpzWriter};
use crate::metrics::{self, Metrics, QueryMode, QuerySet, EVAL_RESOLUTION};

/// What a tracker predicts for a video's queries, in pixels of the stored frames.
#[derive(Clone, Debug)]
pub struct Prediction {
    /// `[n, T, 2]` (x, y), raster convention.
    pub tracks: Array3<f32>,
    /// `[n, T]`, true = predicted occluded.
    pub occluded: Array2<bool>,
    /// `[n, T, 3]` 3D positions in each query's query-frame camera (metres up to scale), for
    /// trackers with 3D output.
    pub xyz: Option<Array3<f32>>,
}

/// Anything that predicts tracks for queries on a video.
pub trait Tracker {
    /// A short name for reports.
    fn name(&self) -> String;
    /// Predicts every query of `queries` (query points as (t, y, x) in pixels) on `video`.
    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction>;
}

/// The floor: every query stays where it was asked, visible, in every frame.
#[derive(Clone, Copy, Debug, Default)]
pub struct StaticTracker;

impl Tracker for StaticTracker {
    fn name(&self) -> String {
        "static".into()
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        let (n, t) = (queries.len(), video.num_frames());
        let mut tracks = Array3::zeros((n, t, 2));
        for (i, q) in queries.query_points.outer_iter().enumerate() {
            for j in 0..t {
                tracks[[i, j, 0]] = q[2];
                tracks[[i, j, 1]] = q[1];
            }
        }
        Ok(Prediction {
            tracks,
            occluded: Array2::from_elem((n, t), false),
            xyz: None,
        })
    }
}

/// Normalised query points (t, y / H, x / W) of a query set given in pixels.
pub fn normalised_queries(queries: &QuerySet, (w, h): (u32, u32)) -> Array2<f32> {
    let mut q = queries.query_points.clone();
    for mut row in q.outer_iter_mut() {
        row[1] = (f64::from(row[1]) / f64::from(h)) as f32;
        row[2] = (f64::from(row[2]) / f64::from(w)) as f32;
    }
    q
}

/// Reads a predictions file (module docs) as a [`Tracker`].
pub struct PredictionsFile {
    reader: NpzReader,
}

impl PredictionsFile {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self> {
        Ok(PredictionsFile {
            reader: NpzReader::open(path)?,
        })
    }
}

/// Largest difference between a file's normalised query coordinate and ours that still counts
/// as the same query (float32 rounding of x / W over a few thousand pixels is far below it).
const QUERY_TOLERANCE: f32 = 1e-4;

impl Tracker for PredictionsFile {
    fn name(&self) -> String {
        format!("predictions {}", self.reader.path().display())
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        let path = self.reader.path().to_path_buf();
        let name = &video.name;
        let (n, t) = (queries.len(), video.num_frames());
        let (w, h) = video.frames.size();
        let key = |k: &str| format!("{name}/{k}");
        if !self.reader.contains(&key("tracks")) {
            return Err(Error::field(
                &path,
                key("tracks"),
                format!("missing: the file has no predictions for video `{name}`"),
            ));
        }
        let qp = self.reader.read_f32(&key("query_points"), 2)?;
        let ours = normalised_queries(queries, (w, h));
        if qp.shape() != ours.shape() {
            return Err(Error::field(
                &path,
                key("query_points"),
                format!(
                    "shape {:?}, but the dataset gives {n} queries in `{}` mode",
                    qp.shape(),
                    query_mode_hint(queries)
                ),
            ));
        }
        for (i, (a, b)) in qp.outer_iter().zip(ours.outer_iter()).enumerate() {
            let same = a
                .iter()
                .zip(b.iter())
                .all(|(x, y)| (x - y).abs() <= QUERY_TOLERANCE);
            if !same {
                return Err(Error::field(
                    &path,
                    key("query_points"),
                    format!(
                        "row {i} is (t, y, x) = ({}, {}, {}), the dataset's query is ({}, {}, {}): \
                         predictions were made for other queries or another query mode",
                        a[0], a[1], a[2], b[0], b[1], b[2]
                    ),
                ));
            }
        }
        let tracks = self.reader.read_f32(&key("tracks"), 3)?;
        if tracks.shape() != [n, t, 2] {
            return Err(Error::field(
                &path,
                key("tracks"),
                format!("shape {:?}, expected [{n}, {t}, 2]", tracks.shape()),
            ));
        }
        let occluded = self.reader.read_bool(&key("occluded"), 2)?;
        if occluded.shape() != [n, t] {
            return Err(Error::field(
                &path,
                key("occluded"),
                format!("shape {:?}, expected [{n}, {t}]", occluded.shape()),
            ));
        }
        let occluded = occluded
            .into_dimensionality::<ndarray::Ix2>()
            .expect("shape checked");
        let mut tracks = tracks
            .into_dimensionality::<ndarray::Ix3>()
            .expect("shape checked");
        for i in 0..n {
            for j in 0..t {
                let (x, y) = (tracks[[i, j, 0]], tracks[[i, j, 1]]);
                if !occluded[[i, j]] && (!x.is_finite() || !y.is_finite()) {
                    return Err(Error::field(
                        &path,
                        key("tracks"),
                        format!("query {i} frame {j} is predicted visible at a non-finite position ({x}, {y})"),
                    ));
                }
                tracks[[i, j, 0]] = (f64::from(x) * f64::from(w)) as f32;
                tracks[[i, j, 1]] = (f64::from(y) * f64::from(h)) as f32;
            }
        }
        let xyz = if self.reader.contains(&key("tracks_3d")) {
            let p = self.reader.read_f32(&key("tracks_3d"), 3)?;
            if p.shape() != [n, t, 3] {
                return Err(Error::field(
                    &path,
                    key("tracks_3d"),
                    format!("shape {:?}, expected [{n}, {t}, 3]", p.shape()),
                ));
            }
            let p = p
                .into_dimensionality::<ndarray::Ix3>()
                .expect("shape checked");
            for i in 0..n {
                for j in 0..t {
                    let v = [p[[i, j, 0]], p[[i, j, 1]], p[[i, j, 2]]];
                    // NaN is "no 3D estimate" (a lifted point without depth): a miss.
                    if v.iter().any(|x| x.is_infinite()) {
                        return Err(Error::field(
                            &path,
                            key("tracks_3d"),
                            format!("query {i} frame {j} has an infinite 3D position {v:?}"),
                        ));
                    }
                }
            }
            Some(p)
        } else {
            None
        };
        Ok(Prediction {
            tracks,
            occluded,
            xyz,
        })
    }
}

/// Several predictions files read as one tracker: each video's predictions come from the one
/// file that holds them.
pub struct MergedPredictions {
    files: Vec<PredictionsFile>,
    /// Video name -> index into `files`.
    owner: BTreeMap<String, usize>,
}

/// At most this many names are spelled out in an error listing videos.
const NAMES_SHOWN: usize = 8;

fn name_list(names: &[&str]) -> String {
    let mut s = names
        .iter()
        .take(NAMES_SHOWN)
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > NAMES_SHOWN {
        s.push_str(&format!(" and {} more", names.len() - NAMES_SHOWN));
    }
    s
}

impl MergedPredictions {
    /// Opens `paths`; a video held by two of them (or a path given twice) is refused.
    pub fn open(paths: &[PathBuf]) -> Result<Self> {
        if paths.is_empty() {
            return Err(Error::Invalid("no predictions files given".into()));
        }
        let mut files = Vec::with_capacity(paths.len());
        let mut owner: BTreeMap<String, usize> = BTreeMap::new();
        let mut dup: Vec<(String, usize, usize)> = Vec::new();
        for (i, p) in paths.iter().enumerate() {
            let f = PredictionsFile::open(p)?;
            let videos = f.videos();
            if videos.is_empty() {
                return Err(Error::format(
                    p,
                    "holds no predictions (no `<video>/tracks` array): not a predictions file",
                ));
            }
            for v in videos {
                if let Some(&j) = owner.get(&v) {
                    dup.push((v, j, i));
                } else {
                    owner.insert(v, i);
                }
            }
            files.push(f);
        }
        if !dup.is_empty() {
            let (v, a, b) = &dup[0];
            let names: Vec<&str> = dup.iter().map(|d| d.0.as_str()).collect();
            return Err(Error::Invalid(format!(
                "{} video(s) have predictions in more than one file: {} (`{v}` is in both {} and {}); \
                 each video must come from exactly one file",
                dup.len(),
                name_list(&names),
                paths[*a].display(),
                paths[*b].display()
            )));
        }
        Ok(MergedPredictions { files, owner })
    }

    /// [`MergedPredictions::open`], then [`MergedPredictions::check_covers`] with the videos of
    /// `shard` of `dataset`.
    pub fn open_covering(paths: &[PathBuf], dataset: &dyn Dataset, shard: Shard) -> Result<Self> {
        let merged = Self::open(paths)?;
        let names: Vec<&str> = shard
            .videos(dataset.len())
            .into_iter()
            .map(|i| dataset.name(i))
            .collect();
        merged.check_covers(&names)?;
        Ok(merged)
    }

    /// Videos with predictions, by name.
    pub fn videos(&self) -> impl Iterator<Item = &str> {
        self.owner.keys().map(String::as_str)
    }

    /// Checks that the files hold exactly the videos `names` (those about to be scored): a
    /// missing video, or one the dataset does not have, is refused, naming them.
    pub fn check_covers(&self, names: &[&str]) -> Result<()> {
        let want: std::collections::BTreeSet<&str> = names.iter().copied().collect();
        let missing: Vec<&str> = names
            .iter()
            .copied()
            .filter(|n| !self.owner.contains_key(*n))
            .collect();
        let extra: Vec<&str> = self.videos().filter(|n| !want.contains(n)).collect();
        let files = || {
            self.files
                .iter()
                .map(|f| f.reader.path().display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        };
        if !missing.is_empty() {
            return Err(Error::Invalid(format!(
                "the predictions files ({}) cover {} of the {} videos; missing: {} \
                 (a shard that did not finish, or not given)",
                files(),
                names.len() - missing.len(),
                names.len(),
                name_list(&missing)
            )));
        }
        if !extra.is_empty() {
            return Err(Error::Invalid(format!(
                "the predictions files ({}) hold {} video(s) the dataset (or shard) does not have: {} \
                 (predictions for another dataset?)",
                files(),
                extra.len(),
                name_list(&extra)
            )));
        }
        Ok(())
    }
}

impl Tracker for MergedPredictions {
    fn name(&self) -> String {
        match self.files.as_slice() {
            [one] => one.name(),
            files => format!("predictions ({} files)", files.len()),
        }
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        match self.owner.get(&video.name) {
            Some(&i) => self.files[i].predict(video, queries),
            None => Err(Error::Invalid(format!(
                "no predictions file holds video `{}`",
                video.name
            ))),
        }
    }
}

impl PredictionsFile {
    /// The videos this file holds predictions for (those with a `<name>/tracks` array).
    pub fn videos(&self) -> Vec<String> {
        self.reader
            .keys()
            .iter()
            .filter_map(|k| k.strip_suffix("/tracks").map(str::to_string))
            .collect()
    }
}

/// One of `n` slices of a dataset's videos: videos `k`, `k + n`, `k + 2n`, ... (`0 <= k < n`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    k: usize,
    n: usize,
}

impl Shard {
    /// Every video.
    pub const ALL: Shard = Shard { k: 0, n: 1 };

    /// This shard's number, from 0.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The number of shards.
    pub fn n(&self) -> usize {
        self.n
    }

    /// A shard, checked (`n >= 1`, `k < n`).
    pub fn new(k: usize, n: usize) -> Result<Self> {
        if n == 0 || k >= n {
            return Err(Error::Invalid(format!(
                "shard {k}/{n}: give K/N with N >= 1 and 0 <= K < N (K counts from 0)"
            )));
        }
        Ok(Shard { k, n })
    }

    /// The indices of the videos of a `len`-video dataset in this shard (empty when `k >= len`).
    pub fn videos(&self, len: usize) -> Vec<usize> {
        (self.k..len).step_by(self.n).collect()
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || Error::Invalid(format!("shard `{s}`: expected K/N, e.g. 0/4"));
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let k: usize = k.trim().parse().map_err(|_| bad())?;
        let n: usize = n.trim().parse().map_err(|_| bad())?;
        Shard::new(k, n)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.k, self.n)
    }
}

impl Serialize for Shard {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

fn query_mode_hint(q: &QuerySet) -> &'static str {
    // Strided sampling can repeat a track; first never does.
    let mut seen = std::collections::HashSet::new();
    if q.track.iter().all(|t| seen.insert(*t)) {
        "first"
    } else {
        "strided"
    }
}

/// Writes predictions in the layout of the module docs.
pub struct PredictionWriter {
    writer: NpzWriter,
}

impl PredictionWriter {
    /// Creates `path` (written in full only when [`PredictionWriter::finish`] succeeds).
    pub fn create(path: &Path) -> Result<Self> {
        Ok(PredictionWriter {
            writer: NpzWriter::create(path)?,
        })
    }

    /// Adds one video's predictions.
    pub fn add(&mut self, video: &Video, queries: &QuerySet, pred: &Prediction) -> Result<()> {
        let (w, h) = video.frames.size();
        let q = normalised_queries(queries, (w, h));
        let mut tracks = pred.tracks.clone();
        for mut p in tracks.lanes_mut(Axis(2)) {
            p[0] = (f64::from(p[0]) / f64::from(w)) as f32;
            p[1] = (f64::from(p[1]) / f64::from(h)) as f32;
        }
        let name = &video.name;
        self.writer.add(
            &format!("{name}/query_points"),
            q.shape(),
            q.as_standard_layout().as_slice().expect("standard layout"),
        )?;
        self.writer.add(
            &format!("{name}/tracks"),
            tracks.shape(),
            tracks
                .as_standard_layout()
                .as_slice()
                .expect("standard layout"),
        )?;
        self.writer.add(
            &format!("{name}/occluded"),
            pred.occluded.shape(),
            pred.occluded
                .as_standard_layout()
                .as_slice()
                .expect("standard layout"),
        )?;
        if let Some(p) = &pred.xyz {
            self.writer.add(
                &format!("{name}/tracks_3d"),
                p.shape(),
                p.as_standard_layout().as_slice().expect("standard layout"),
            )?;
        }
        Ok(())
    }

    /// Completes the file.
    pub fn finish(self) -> Result<()> {
        self.writer.finish()
    }
}

/// One video's scores.
#[derive(Clone, Debug, Serialize)]
pub struct VideoReport {
    pub name: String,
    pub num_queries: usize,
    #[serde(flatten)]
    pub metrics: Metrics,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dynamic: Option<Metrics>,
    #[serde(rename = "static", skip_serializing_if = "Option::is_none")]
    pub static_: Option<Metrics>,
    /// The 3D scores (`eval --3d`).
    #[serde(rename = "3d", skip_serializing_if = "Option::is_none")]
    pub three_d: Option<three_d::Video3d>,
}

/// A whole evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub dataset: PathBuf,
    pub tracker: String,
    pub query_mode: QueryMode,
    /// `dataset` where the queries are the dataset's own (TAP-Vid-3D's `queries_xyt` under
    /// `--3d`; the query mode then does not apply), absent where they were sampled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queries: Option<&'static str>,
    /// The shard evaluated (absent: the whole dataset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub videos: Vec<VideoReport>,
    /// Plain mean over videos (tapnet's benchmark score).
    pub mean: Metrics,
    /// Mean over videos with dynamic queries, of the metrics over those queries.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dynamic: Option<Metrics>,
    /// Mean over videos with static queries, of the metrics over those queries.
    #[serde(rename = "static", skip_serializing_if = "Option::is_none")]
    pub static_: Option<Metrics>,
    /// The 3D part (`eval --3d`): means under both protocols.
    #[serde(rename = "3d", skip_serializing_if = "Option::is_none")]
    pub three_d: Option<three_d::Report3d>,
}

/// Scores `pred` for `queries` of `video`, at 256x256 (optionally only the queries in `rows`).
fn score(
    video: &Video,
    queries: &QuerySet,
    pred: &Prediction,
    mode: QueryMode,
    rows: Option<&[usize]>,
) -> Result<Metrics> {
    let size = video.frames.size();
    let eval = (EVAL_RESOLUTION, EVAL_RESOLUTION);
    let gt_tracks =
        metrics::scale_to_eval(queries.gather3(video.tracks.view())?.view(), size, eval)?;
    let gt_occ = queries.gather2(video.occluded.view())?;
    let pred_tracks = metrics::scale_to_eval(pred.tracks.view(), size, eval)?;
    let mut qp = queries.query_points.clone();
    let (sx, sy) = (
        f64::from(EVAL_RESOLUTION) / f64::from(size.0),
        f64::from(EVAL_RESOLUTION) / f64::from(size.1),
    );
    for mut r in qp.outer_iter_mut() {
        r[1] = (f64::from(r[1]) * sy) as f32;
        r[2] = (f64::from(r[2]) * sx) as f32;
    }
    match rows {
        None => metrics::tapvid_metrics(
            qp.view(),
            gt_occ.view(),
            gt_tracks.view(),
            pred.occluded.view(),
            pred_tracks.view(),
            mode,
        ),
        Some(rows) => {
            let sel2 = |a: ArrayView2<bool>| a.select(Axis(0), rows);
            metrics::tapvid_metrics(
                qp.select(Axis(0), rows).view(),
                sel2(gt_occ.view()).view(),
                gt_tracks.select(Axis(0), rows).view(),
                sel2(pred.occluded.view()).view(),
                pred_tracks.select(Axis(0), rows).view(),
                mode,
            )
        }
    }
}

/// Runs `tracker` over every video of `dataset` and scores it. `predictions`, when given,
/// receives what the tracker predicted; `progress` is called after each video with its name.
pub fn evaluate(
    dataset: &dyn Dataset,
    tracker: &mut dyn Tracker,
    mode: QueryMode,
    predictions: Option<&mut PredictionWriter>,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    evaluate_shard(dataset, tracker, mode, Shard::ALL, predictions, progress)
}

/// [`evaluate`] on the videos of `shard` only (the report's mean is over those).
pub fn evaluate_shard(
    dataset: &dyn Dataset,
    tracker: &mut dyn Tracker,
    mode: QueryMode,
    shard: Shard,
    predictions: Option<&mut PredictionWriter>,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    evaluate_with(dataset, tracker, mode, shard, None, predictions, progress)
}

/// [`evaluate_shard`], and with `three_d` the 3D scores too ([`three_d`]: the dataset's 3D
/// ground truth, in the query cameras, under tapnet's protocol and the paper's). A dataset
/// without 3D ground truth is refused by name before anything is tracked.
pub fn evaluate_with(
    dataset: &dyn Dataset,
    tracker: &mut dyn Tracker,
    mode: QueryMode,
    shard: Shard,
    three_d: Option<&three_d::Options3d>,
    mut predictions: Option<&mut PredictionWriter>,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    if dataset.is_empty() {
        return Err(Error::format(dataset.path(), "the dataset holds no videos"));
    }
    let indices = shard.videos(dataset.len());
    if indices.is_empty() {
        return Err(Error::Invalid(format!(
            "shard {shard} holds no videos: {} has {} (use at most {} shards)",
            dataset.path().display(),
            dataset.len(),
            dataset.len()
        )));
    }
    let mut videos = Vec::with_capacity(indices.len());
    let mut dataset_queries = false;
    for i in indices {
        let video = dataset.video(i)?;
        let (queries, own) = match three_d {
            Some(_) => {
                three_d::check_truth(&video)
                    .map_err(|e| Error::Invalid(format!("{}: {e}", dataset.path().display())))?;
                three_d::queries(&video, mode)?
            }
            None => (
                metrics::sample_queries(video.occluded.view(), video.tracks.view(), mode)?,
                false,
            ),
        };
        dataset_queries |= own;
        // With the dataset's queries every frame but the query frame is scored in 2D.
        let mode2d = if own { QueryMode::Strided } else { mode };
        let mut pred = tracker.predict(&video, &queries)?;
        let n = queries.len();
        if pred.tracks.shape() != [n, video.num_frames(), 2]
            || pred.occluded.shape() != [n, video.num_frames()]
        {
            return Err(Error::Invalid(format!(
                "tracker `{}` returned tracks {:?} / occlusion {:?} for {n} queries of {} frames on video `{}`",
                tracker.name(),
                pred.tracks.shape(),
                pred.occluded.shape(),
                video.num_frames(),
                video.name
            )));
        }
        let scores_3d = match three_d {
            Some(o) => {
                let xyz = three_d::positions(
                    &o.lifting,
                    &tracker.name(),
                    &video,
                    &queries,
                    &pred,
                    &mut || {},
                )?;
                let v = three_d::score_video(
                    &video,
                    &queries,
                    xyz.view(),
                    pred.occluded.view(),
                    o.scaling,
                )?;
                pred.xyz = Some(xyz);
                Some(v)
            }
            None => None,
        };
        if let Some(w) = predictions.as_deref_mut() {
            w.add(&video, &queries, &pred)?;
        }
        let all = score(&video, &queries, &pred, mode2d, None)?;
        let (mut dynamic, mut static_) = (None, None);
        if let Some(labels) = &video.dynamic {
            let (dyn_rows, static_rows): (Vec<usize>, Vec<usize>) =
                (0..n).partition(|&r| labels[queries.track[r]]);
            if !dyn_rows.is_empty() {
                dynamic = Some(score(&video, &queries, &pred, mode2d, Some(&dyn_rows))?);
            }
            if !static_rows.is_empty() {
                static_ = Some(score(&video, &queries, &pred, mode2d, Some(&static_rows))?);
            }
        }
        progress(&video.name);
        videos.push(VideoReport {
            name: video.name.clone(),
            num_queries: n,
            metrics: all,
            dynamic,
            static_,
            three_d: scores_3d,
        });
    }
    let mean = metrics::mean(&videos.iter().map(|v| v.metrics.clone()).collect::<Vec<_>>());
    let split = |f: fn(&VideoReport) -> Option<&Metrics>| {
        let v: Vec<Metrics> = videos.iter().filter_map(|r| f(r).cloned()).collect();
        (!v.is_empty()).then(|| metrics::mean(&v))
    };
    let dynamic = split(|r| r.dynamic.as_ref());
    let static_ = split(|r| r.static_.as_ref());
    let three_d = three_d.map(|o| {
        let v: Vec<&three_d::Video3d> = videos.iter().filter_map(|v| v.three_d.as_ref()).collect();
        three_d::Report3d::from_videos(o, &v)
    });
    Ok(Report {
        dataset: dataset.path().to_path_buf(),
        tracker: tracker.name(),
        query_mode: mode,
        queries: dataset_queries.then_some("dataset"),
        shard: (shard != Shard::ALL).then_some(shard),
        videos,
        mean,
        dynamic,
        static_,
        three_d,
    })
}

/// Scores the predictions files `paths` (together holding every video of `shard` exactly once,
/// checked before anything is scored) on `dataset`.
pub fn score_predictions(
    dataset: &dyn Dataset,
    paths: &[PathBuf],
    mode: QueryMode,
    shard: Shard,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    score_predictions_with(dataset, paths, mode, shard, None, progress)
}

/// [`score_predictions`], with the 3D scores too when `three_d` is given (the files' own
/// `<video>/tracks_3d` with [`three_d::Lifting::Tracker`]).
pub fn score_predictions_with(
    dataset: &dyn Dataset,
    paths: &[PathBuf],
    mode: QueryMode,
    shard: Shard,
    three_d: Option<&three_d::Options3d>,
    progress: &mut dyn FnMut(&str),
) -> Result<Report> {
    let mut merged = MergedPredictions::open_covering(paths, dataset, shard)?;
    evaluate_with(dataset, &mut merged, mode, shard, three_d, None, progress)
}

/// The headline metrics, in the order tables print them.
pub const HEADLINE: [(&str, &str); 3] = [
    ("average_jaccard", "AJ"),
    ("average_pts_within_thresh", "delta_avg"),
    ("occlusion_accuracy", "OA"),
];

impl Report {
    /// A plain-text table: one row per video, then the mean (and splits), values x100.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let width = self
            .videos
            .iter()
            .map(|v| v.name.len())
            .chain([8])
            .max()
            .unwrap_or(8);
        let mut s = String::new();
        let _ = write!(s, "{:<width$} {:>7}", "video", "queries");
        for (_, short) in HEADLINE {
            let _ = write!(s, " {short:>9}");
        }
        s.push('\n');
        let row = |s: &mut String, name: &str, n: Option<usize>, m: &Metrics| {
            let _ = write!(
                s,
                "{name:<width$} {:>7}",
                n.map_or(String::new(), |n| n.to_string())
            );
            for (key, _) in HEADLINE {
                let v = m.get(key).unwrap_or(f64::NAN) * 100.0;
                let _ = write!(s, " {v:>9.2}");
            }
            s.push('\n');
        };
        for v in &self.videos {
            row(&mut s, &v.name, Some(v.num_queries), &v.metrics);
        }
        let total: usize = self.videos.iter().map(|v| v.num_queries).sum();
        row(&mut s, "mean", Some(total), &self.mean);
        if let Some(m) = &self.dynamic {
            row(&mut s, "dynamic", None, m);
        }
        if let Some(m) = &self.static_ {
            row(&mut s, "static", None, m);
        }
        if let Some(r) = &self.three_d {
            s.push_str(&self.table_3d(r, width));
        }
        s
    }

    /// The 3D table: tapnet's 3D-AJ, APD and OA, and the paper's APD (fixed thresholds).
    fn table_3d(&self, r: &three_d::Report3d, width: usize) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let scaling = serde_json::to_value(r.scaling)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        let lifting = match r.lifting {
            "gt-depth" => {
                "lifted with the ground truth's depth, intrinsics and cameras (an upper bound)"
            }
            "pointmap" => "lifted with our network's pointmap",
            _ => "the tracker's own 3D positions",
        };
        let _ = writeln!(
            s,
            "\n3D ({lifting}; scored in each query frame's camera, x100)\n\
             tapnet: {scaling} scaling, depth-adaptive thresholds; pointst3r: median scaling, \
             APD at 0.1 / 0.3 / 0.5 / 1.0 m"
        );
        let _ = writeln!(
            s,
            "{:<width$} {:>9} {:>9} {:>9} {:>11}",
            "video", "3D-AJ", "APD", "OA", "pointst3r"
        );
        let row = |s: &mut String, name: &str, m: &three_d::Scores3d| {
            let g = |m: &Metrics, k: &str| m.get(k).unwrap_or(f64::NAN) * 100.0;
            let _ = writeln!(
                s,
                "{name:<width$} {:>9.2} {:>9.2} {:>9.2} {:>11.2}",
                g(&m.tapnet, "average_jaccard"),
                g(&m.tapnet, "average_pts_within_thresh"),
                g(&m.tapnet, "occlusion_accuracy"),
                g(&m.pointst3r, "average_pts_within_thresh"),
            );
        };
        let mut assumed = Vec::new();
        for v in &self.videos {
            if let Some(d) = &v.three_d {
                row(&mut s, &v.name, &d.all);
                if d.camera == three_d::Camera::AssumedStatic {
                    assumed.push(v.name.as_str());
                }
            }
        }
        row(&mut s, "mean", &r.mean);
        if let Some(m) = &r.dynamic {
            row(&mut s, "dynamic", m);
        }
        if let Some(m) = &r.static_ {
            row(&mut s, "static", m);
        }
        if !assumed.is_empty() {
            let _ = writeln!(
                s,
                "camera taken as static (camera-frame 3D without extrinsics_w2c): {}",
                name_list(&assumed)
            );
        }
        s
    }

    /// The JSON document of `eval --json`: `{"videos": [...], "mean": {...}, ...}`, fractions.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("reports serialise")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Frames;
    use crate::io::Bytes;

    fn video(tracks: Vec<f32>, occluded: Vec<bool>, n: usize, t: usize) -> Video {
        Video {
            name: "v".into(),
            frames: Frames::Raw {
                data: Bytes::owned(vec![0; t * 16 * 8 * 3]),
                len: t,
                width: 16,
                height: 8,
            },
            tracks: Array3::from_shape_vec((n, t, 2), tracks).unwrap(),
            occluded: Array2::from_shape_vec((n, t), occluded).unwrap(),
            valid: None,
            tracks_3d: None,
            points_3d_frame: None,
            intrinsics: None,
            extrinsics_w2c: None,
            dynamic: Some((0..n).map(|i| i == 0).collect()),
            queries_txy: None,
        }
    }

    struct One(Video);
    impl Dataset for One {
        fn format(&self) -> crate::data::Format {
            crate::data::Format::Synth
        }
        fn path(&self) -> &Path {
            Path::new("mem")
        }
        fn len(&self) -> usize {
            1
        }
        fn name(&self, _: usize) -> &str {
            "v"
        }
        fn video(&self, _: usize) -> Result<Video> {
            Ok(self.0.clone())
        }
    }

    #[test]
    fn static_tracker_scores_by_hand() {
        // Track 0 (dynamic) moves 1 px/frame in x at 16x8 -> 16 px/frame at 256x256; track 1
        // (static) does not move. 3 frames, both visible from frame 0. Query mode first:
        // frames 1 and 2 are scored.
        let v = video(
            vec![1.0, 1.0, 2.0, 1.0, 3.0, 1.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0],
            vec![false; 6],
            2,
            3,
        );
        let mut tr = StaticTracker;
        let r = evaluate(&One(v), &mut tr, QueryMode::First, None, &mut |_| {}).unwrap();
        let m = &r.mean;
        // Track 1: both scored frames hit at every threshold. Track 0: errors 16 and 32 px at
        // 256x256, so no hit at any threshold (16 is not < 16). pts_within_d = 2/4 for all d.
        assert_eq!(m.get("average_pts_within_thresh"), Some(0.5));
        // Everything predicted visible and visible: OA = 1.
        assert_eq!(m.get("occlusion_accuracy"), Some(1.0));
        // jaccard_d = TP / (visible + FP) = 2 / (4 + 2).
        assert!((m.get("average_jaccard").unwrap() - 2.0 / 6.0).abs() < 1e-12);
        assert_eq!(
            r.dynamic.as_ref().unwrap().get("average_pts_within_thresh"),
            Some(0.0)
        );
        assert_eq!(
            r.static_.as_ref().unwrap().get("average_pts_within_thresh"),
            Some(1.0)
        );
        assert!(r.table().contains("mean"));
        let j: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
        assert_eq!(j["mean"]["average_pts_within_thresh"], 0.5);
        assert_eq!(j["videos"][0]["name"], "v");
    }

    struct Many(Vec<Video>);
    impl Dataset for Many {
        fn format(&self) -> crate::data::Format {
            crate::data::Format::Synth
        }
        fn path(&self) -> &Path {
            Path::new("mem")
        }
        fn len(&self) -> usize {
            self.0.len()
        }
        fn name(&self, i: usize) -> &str {
            &self.0[i].name
        }
        fn video(&self, i: usize) -> Result<Video> {
            Ok(self.0[i].clone())
        }
    }

    #[test]
    fn shards_parse_and_slice() {
        let s: Shard = "1/4".parse().unwrap();
        assert_eq!(s, Shard { k: 1, n: 4 });
        assert_eq!(s.videos(10), vec![1, 5, 9]);
        assert_eq!(s.to_string(), "1/4");
        assert_eq!(Shard::ALL.videos(3), vec![0, 1, 2]);
        assert_eq!(
            "3/4".parse::<Shard>().unwrap().videos(3),
            Vec::<usize>::new()
        );
        for bad in ["4/4", "1/0", "a/2", "1", "-1/2", "1/2/3"] {
            let e = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(e.contains("shard"), "{bad}: {e}");
        }
        // Every video lands in exactly one shard.
        let mut all: Vec<usize> = (0..3).flat_map(|k| Shard { k, n: 3 }.videos(11)).collect();
        all.sort_unstable();
        assert_eq!(all, (0..11).collect::<Vec<_>>());
    }

    #[test]
    fn sharded_predictions_merge_to_the_whole_evaluation() {
        // Five videos whose tracks move differently, so per-video scores differ.
        let videos: Vec<Video> = (0..5)
            .map(|i| {
                let d = i as f32 * 0.3;
                let mut v = video(
                    vec![
                        1.0,
                        1.0,
                        2.0 + d,
                        1.0,
                        3.0 + d,
                        1.0,
                        5.0,
                        5.0,
                        5.0,
                        5.0 + d,
                        5.0,
                        5.0,
                    ],
                    vec![false; 6],
                    2,
                    3,
                );
                v.name = format!("vid{i}");
                v
            })
            .collect();
        let ds = Many(videos.clone());
        let whole = evaluate(&ds, &mut StaticTracker, QueryMode::First, None, &mut |_| {}).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut paths = Vec::new();
        for k in 0..2 {
            let p = dir.path().join(format!("shard-{k}.npz"));
            let mut w = PredictionWriter::create(&p).unwrap();
            let r = evaluate_shard(
                &ds,
                &mut StaticTracker,
                QueryMode::First,
                Shard { k, n: 2 },
                Some(&mut w),
                &mut |_| {},
            )
            .unwrap();
            w.finish().unwrap();
            assert_eq!(r.videos.len(), if k == 0 { 3 } else { 2 });
            assert_eq!(r.shard, Some(Shard { k, n: 2 }));
            paths.push(p);
        }
        // Any order of the files gives the whole evaluation.
        paths.reverse();
        let merged =
            score_predictions(&ds, &paths, QueryMode::First, Shard::ALL, &mut |_| {}).unwrap();
        assert_eq!(merged.mean, whole.mean);
        assert_eq!(merged.shard, None);
        let names: Vec<&str> = merged.videos.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(names, ["vid0", "vid1", "vid2", "vid3", "vid4"]);
        // A missing shard: the missing videos are named.
        let e = score_predictions(&ds, &paths[..1], QueryMode::First, Shard::ALL, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cover 2 of the 5") && e.contains("`vid0`, `vid2`, `vid4`"),
            "{e}"
        );
        // A file given twice: the duplicated videos and both files are named.
        let twice = vec![paths[0].clone(), paths[1].clone(), paths[0].clone()];
        let e = score_predictions(&ds, &twice, QueryMode::First, Shard::ALL, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("more than one file") && e.contains("`vid1`, `vid3`"),
            "{e}"
        );
        assert!(e.contains("shard-1.npz"), "{e}");
        // Predictions for videos the dataset lacks.
        let fewer = Many(videos[..4].to_vec());
        let e = score_predictions(&fewer, &paths, QueryMode::First, Shard::ALL, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not have: `vid4`"), "{e}");
        // One shard's file scores that shard.
        let one = score_predictions(
            &ds,
            &paths[1..],
            QueryMode::First,
            Shard { k: 0, n: 2 },
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(one.videos.len(), 3);
        // Too many shards for the dataset.
        let e = evaluate_shard(
            &ds,
            &mut StaticTracker,
            QueryMode::First,
            Shard { k: 5, n: 6 },
            None,
            &mut |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("holds no videos"), "{e}");
    }

    #[test]
    fn predictions_round_trip_and_mismatch_is_refused() {
        let v = video(
            vec![1.0, 1.0, 2.0, 1.0, 3.0, 1.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0],
            vec![false; 6],
            2,
            3,
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("pred.npz");
        let mut w = PredictionWriter::create(&p).unwrap();
        let ds = One(v.clone());
        let a = evaluate(
            &ds,
            &mut StaticTracker,
            QueryMode::First,
            Some(&mut w),
            &mut |_| {},
        )
        .unwrap();
        w.finish().unwrap();
        let mut f = PredictionsFile::open(&p).unwrap();
        let b = evaluate(&ds, &mut f, QueryMode::First, None, &mut |_| {}).unwrap();
        assert_eq!(a.mean, b.mean);
        // Strided mode samples other queries (track 0 at t=0 only, with 3 frames): refused.
        let mut f = PredictionsFile::open(&p).unwrap();
        let mut v2 = v;
        v2.occluded[[1, 0]] = true;
        let e = evaluate(&One(v2), &mut f, QueryMode::First, None, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("v/query_points"), "{e}");
    }
}
