//! `pointst3r._native`: the library's tracker, evaluation and metrics for Python, in numpy
//! terms. The public API is the pure-Python package `pointst3r` (python/pointst3r), which checks
//! arguments and documents them; this module does the work with the GIL released.

use std::path::PathBuf;
use std::sync::Mutex;

use clap::ValueEnum;
use numpy::{
    PyArray1, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyReadonlyArray4,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use pointst3r::data::{self, Format};
use pointst3r::eval::{self, three_d, PredictionWriter, Shard};
use pointst3r::io::frames::FrameSource;
use pointst3r::metrics::tapvid3d::Scaling;
use pointst3r::metrics::{self, QueryMode};
use pointst3r::runtime::{bundle, FrameView};
use pointst3r::Error;
use pointst3r::{
    Bundle, Decode, LoadOptions, ModelTracker, Network, PointTracker, Query, TrackPoint,
    TrackerOptions, ViterbiParams,
};

/// The library's error as the Python exception a Python user expects.
fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    match &e {
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(msg)
        }
        Error::Io { .. } => PyOSError::new_err(msg),
        _ => PyValueError::new_err(msg),
    }
}

fn parse_mode(s: &str) -> PyResult<QueryMode> {
    QueryMode::from_str(s, true)
        .map_err(|_| PyValueError::new_err(format!("query_mode `{s}`: give `first` or `strided`")))
}

/// (t, x, y) rows as queries, checked to be whole frame indices below `frames` (if given).
fn queries(q: &PyReadonlyArray2<f32>, frames: Option<usize>) -> PyResult<Vec<Query>> {
    let a = q.as_array();
    if a.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "queries: shape {:?}, expected [N, 3] rows of (t, x, y)",
            a.shape()
        )));
    }
    let mut out = Vec::with_capacity(a.nrows());
    for (i, r) in a.outer_iter().enumerate() {
        let t = r[0];
        if !(t.is_finite() && t >= 0.0 && t.fract() == 0.0) {
            return Err(PyValueError::new_err(format!(
                "queries[{i}]: frame index t = {t} is not a whole number >= 0"
            )));
        }
        if let Some(n) = frames.filter(|&n| t as usize >= n) {
            return Err(PyValueError::new_err(format!(
                "queries[{i}]: frame index t = {t}, but the video has {n} frames"
            )));
        }
        out.push(Query {
            t: t as usize,
            x: r[1],
            y: r[2],
        });
    }
    if out.is_empty() {
        return Err(PyValueError::new_err(
            "queries: no rows (give at least one query)",
        ));
    }
    Ok(out)
}

/// The points of frames `0..frames` of a tracker as numpy arrays (N-major).
struct Arrays {
    n: usize,
    t: usize,
    xy: Vec<f32>,
    visible: Vec<bool>,
    scores: Vec<f32>,
    xyz: Vec<f32>,
}

impl Arrays {
    fn new(n: usize, t: usize, get: impl Fn(usize, usize) -> TrackPoint, three_d: bool) -> Self {
        let mut a = Arrays {
            n,
            t,
            xy: Vec::with_capacity(n * t * 2),
            visible: Vec::with_capacity(n * t),
            scores: Vec::with_capacity(n * t),
            xyz: Vec::with_capacity(if three_d { n * t * 3 } else { 0 }),
        };
        for i in 0..n {
            for j in 0..t {
                let p = get(i, j);
                a.xy.extend([p.x, p.y]);
                a.visible.push(p.visible);
                a.scores.push(p.score);
                if three_d {
                    a.xyz.extend(p.xyz);
                }
            }
        }
        a
    }

    /// `(xy, visible, scores[, xyz])`, shaped `[N, T, ...]`, or `[N, ...]` when `one_frame`.
    fn into_py(self, py: Python<'_>, one_frame: bool) -> PyResult<Py<PyAny>> {
        let (n, t) = (self.n, self.t);
        let dims = |k: usize| -> Vec<usize> {
            let mut d = vec![n];
            if !one_frame {
                d.push(t);
            }
            if k > 0 {
                d.push(k);
            }
            d
        };
        let xy = PyArray1::from_vec(py, self.xy).reshape(dims(2))?;
        let vis = PyArray1::from_vec(py, self.visible).reshape(dims(0))?;
        let sc = PyArray1::from_vec(py, self.scores).reshape(dims(0))?;
        if self.xyz.is_empty() {
            Ok((xy, vis, sc).into_pyobject(py)?.into_any().unbind())
        } else {
            let xyz = PyArray1::from_vec(py, self.xyz).reshape(dims(3))?;
            Ok((xy, vis, sc, xyz).into_pyobject(py)?.into_any().unbind())
        }
    }
}

/// Frames of a contiguous uint8 [T, H, W, 3] array, borrowed.
fn frame_views(slice: &[u8], t: usize, h: usize, w: usize) -> Vec<FrameView<'_>> {
    let len = h * w * 3;
    (0..t)
        .map(|i| {
            FrameView::from_raw(w as u32, h as u32, &slice[i * len..(i + 1) * len])
                .expect("sized from the array's shape")
        })
        .collect()
}

/// A started stream: queries, and the tracker once the first frame gave the frame size.
struct Stream {
    queries: Vec<Query>,
    history: Option<usize>,
    lookback: Option<usize>,
    tracker: Option<PointTracker>,
}

#[pyclass(module = "pointst3r._native")]
struct Tracker {
    model: ModelTracker,
    dir: PathBuf,
    stream: Mutex<Option<Stream>>,
}

/// `decode` ("argmax" or "viterbi") and the Viterbi parameters (None: the defaults), as the
/// CLI's `--decode` and `--viterbi-*` flags; `viterbi_*` with "argmax" is refused.
#[allow(clippy::too_many_arguments)]
fn parse_decode(
    decode: &str,
    viterbi_k: Option<usize>,
    viterbi_sigma: Option<f32>,
    viterbi_cap: Option<f32>,
    viterbi_temperature: Option<f32>,
    viterbi_occluded_motion: Option<f32>,
    viterbi_stay: Option<bool>,
    viterbi_lag: Option<usize>,
) -> PyResult<Decode> {
    Ok(match decode {
        "argmax" => {
            if viterbi_k.is_some()
                || viterbi_sigma.is_some()
                || viterbi_cap.is_some()
                || viterbi_temperature.is_some()
                || viterbi_occluded_motion.is_some()
                || viterbi_stay.is_some()
                || viterbi_lag.is_some()
            {
                return Err(PyValueError::new_err(
                    "viterbi_* parameters need decode=\"viterbi\"",
                ));
            }
            Decode::Argmax
        }
        "viterbi" => {
            let d = ViterbiParams::default();
            let p = ViterbiParams {
                k: viterbi_k.unwrap_or(d.k),
                sigma: viterbi_sigma.unwrap_or(d.sigma),
                cap: viterbi_cap.unwrap_or(d.cap),
                temperature: viterbi_temperature.unwrap_or(d.temperature),
                occluded_motion: viterbi_occluded_motion.unwrap_or(d.occluded_motion),
                stay: viterbi_stay.unwrap_or(d.stay),
            };
            p.validate().map_err(PyValueError::new_err)?;
            Decode::Viterbi(p)
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "decode `{other}`: give \"argmax\" or \"viterbi\""
            )))
        }
    })
}

#[pymethods]
impl Tracker {
    #[new]
    #[pyo3(signature = (model=None, precision=None, threads=None, three_d=false, refine=false,
        decode="argmax", viterbi_k=None, viterbi_sigma=None, viterbi_cap=None,
        viterbi_temperature=None, viterbi_occluded_motion=None, viterbi_lag=None,
    viterbi_stay=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: Option<PathBuf>,
        precision: Option<String>,
        threads: Option<usize>,
        three_d: bool,
        refine: bool,
        decode: &str,
        viterbi_k: Option<usize>,
        viterbi_sigma: Option<f32>,
        viterbi_cap: Option<f32>,
        viterbi_temperature: Option<f32>,
        viterbi_occluded_motion: Option<f32>,
        viterbi_lag: Option<usize>,
        viterbi_stay: Option<bool>,
    ) -> PyResult<Self> {
        let decode = parse_decode(
            decode,
            viterbi_k,
            viterbi_sigma,
            viterbi_cap,
            viterbi_temperature,
            viterbi_occluded_motion,
            viterbi_stay,
            viterbi_lag,
        )?;
        let dir = match model {
            Some(d) => d,
            None => default_dir(precision.as_deref())?,
        };
        let mut opts = TrackerOptions {
            three_d,
            refine,
            decode,
            lag: viterbi_lag,
            ..TrackerOptions::default()
        };
        if let Some(n) = threads {
            if n == 0 {
                return Err(PyValueError::new_err(
                    "threads must be at least 1 (or None)",
                ));
            }
            opts.threads = n;
        }
        let d = dir.clone();
        let model = py
            .detach(move || {
                let b = Bundle::open(&d)?;
                ModelTracker::load(&b, opts)
            })
            .map_err(py_err)?;
        Ok(Tracker {
            model,
            dir,
            stream: Mutex::new(None),
        })
    }

    /// The bundle folder.
    #[getter]
    fn model_dir(&self) -> PathBuf {
        self.dir.clone()
    }

    /// The bundle's name (model.json).
    #[getter]
    fn name(&self) -> String {
        self.model.network().bundle().manifest().name.clone()
    }

    /// (width, height) the network takes; frames of any size are resized to it.
    #[getter]
    fn input_size(&self) -> (u32, u32) {
        self.model.network().input_size()
    }

    #[getter]
    fn three_d(&self) -> bool {
        self.model.options().three_d
    }

    #[getter]
    fn threads(&self) -> usize {
        self.model.options().threads
    }

    /// "argmax" or "viterbi".
    #[getter]
    fn decode(&self) -> &'static str {
        match self.model.options().decode {
            Decode::Argmax => "argmax",
            Decode::Viterbi(_) => "viterbi",
        }
    }

    /// Batch: tracks `queries` (float32 [N, 3] of (t, x, y)) through `video` (contiguous uint8
    /// [T, H, W, 3]).
    fn track(
        &self,
        py: Python<'_>,
        video: PyReadonlyArray4<u8>,
        queries: PyReadonlyArray2<f32>,
    ) -> PyResult<Py<PyAny>> {
        let shape = video.shape().to_vec();
        let (t, h, w) = (shape[0], shape[1], shape[2]);
        let q = self::queries(&queries, Some(t))?;
        let slice = video
            .as_slice()
            .map_err(|_| PyValueError::new_err("video must be C-contiguous"))?;
        let frames = frame_views(slice, t, h, w);
        let model = &self.model;
        let tracks = py.detach(|| model.track(&frames, &q)).map_err(py_err)?;
        let three_d = model.options().three_d;
        Arrays::new(q.len(), t, |i, j| tracks.get(i, j), three_d).into_py(py, false)
    }

    /// Streaming: starts a new stream of frames for `queries` (float32 [N, 3] of (t, x, y);
    /// no rows with a `lookback`, to add them later), replacing any stream in progress;
    /// `history`: frames of points kept once every query frame has arrived (None: all);
    /// `lookback`: frames a query added with `add_queries` is tracked back through (None: it
    /// cannot be added once the newest frame's tokens are dropped).
    #[pyo3(signature = (queries, history=None, lookback=None))]
    fn start(
        &self,
        queries: PyReadonlyArray2<f32>,
        history: Option<usize>,
        lookback: Option<usize>,
    ) -> PyResult<()> {
        let q = if queries.as_array().nrows() == 0 && lookback.is_some() {
            Vec::new()
        } else {
            self::queries(&queries, None)?
        };
        *self.stream.lock().map_err(|_| poisoned())? = Some(Stream {
            queries: q,
            history,
            lookback,
            tracker: None,
        });
        Ok(())
    }

    /// Streaming: adds queries at points (float32 [M, 2] of (x, y)) of the newest frame
    /// pushed; returns their slots (indices into push_frame's rows), freed slots first.
    fn add_queries(&self, py: Python<'_>, points: PyReadonlyArray2<f32>) -> PyResult<Vec<usize>> {
        let a = points.as_array();
        if a.ncols() != 2 {
            return Err(PyValueError::new_err(format!(
                "points: shape {:?}, expected [M, 2] rows of (x, y)",
                a.shape()
            )));
        }
        let xy: Vec<(f32, f32)> = a.outer_iter().map(|r| (r[0], r[1])).collect();
        let mut guard = self.stream.lock().map_err(|_| poisoned())?;
        let stream = guard
            .as_mut()
            .ok_or_else(|| PyRuntimeError::new_err("no stream: call start(queries) first"))?;
        let tracker = stream.tracker.as_mut().ok_or_else(|| {
            PyRuntimeError::new_err(
                "add_queries needs a frame pushed first (queries of the first frame go to start)",
            )
        })?;
        py.detach(|| tracker.add_queries(&xy)).map_err(py_err)
    }

    /// Streaming: stops tracking the queries in `slots` (their slots are reused by later
    /// add_queries; their points so far stay in result() until then).
    fn remove_queries(&self, slots: Vec<usize>) -> PyResult<()> {
        let mut guard = self.stream.lock().map_err(|_| poisoned())?;
        let stream = guard
            .as_mut()
            .ok_or_else(|| PyRuntimeError::new_err("no stream: call start(queries) first"))?;
        let tracker = stream
            .tracker
            .as_mut()
            .ok_or_else(|| PyRuntimeError::new_err("remove_queries needs a frame pushed first"))?;
        tracker.remove_queries(&slots).map_err(py_err)
    }

    /// Streaming: the query (t, x, y) in each slot, NaN rows for removed ones.
    fn stream_queries(&self) -> PyResult<Vec<(f32, f32, f32)>> {
        let guard = self.stream.lock().map_err(|_| poisoned())?;
        let stream = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("no stream: call start(queries) first"))?;
        Ok(match &stream.tracker {
            Some(tr) => (0..tr.num_queries())
                .map(|s| {
                    tr.query(s)
                        .map_or((f32::NAN, f32::NAN, f32::NAN), |q| (q.t as f32, q.x, q.y))
                })
                .collect(),
            None => stream
                .queries
                .iter()
                .map(|q| (q.t as f32, q.x, q.y))
                .collect(),
        })
    }

    /// Streaming: pushes the next frame (contiguous uint8 [H, W, 3]); returns its points
    /// (xy float32 [N, 2], visible bool [N], scores float32 [N], and xyz [N, 3] with 3D).
    fn push_frame(&self, py: Python<'_>, frame: PyReadonlyArray3<u8>) -> PyResult<Py<PyAny>> {
        let shape = frame.shape().to_vec();
        let (h, w) = (shape[0], shape[1]);
        let slice = frame
            .as_slice()
            .map_err(|_| PyValueError::new_err("frame must be C-contiguous"))?;
        let view = FrameView::from_raw(w as u32, h as u32, slice)
            .ok_or_else(|| PyValueError::new_err("frame is smaller than its shape"))?;
        let mut guard = self.stream.lock().map_err(|_| poisoned())?;
        let stream = guard
            .as_mut()
            .ok_or_else(|| PyRuntimeError::new_err("no stream: call start(queries) first"))?;
        let net = self.model.network_arc();
        let opts = TrackerOptions {
            history: stream.history,
            lookback: stream.lookback,
            ..*self.model.options()
        };
        let points = py
            .detach(|| -> pointst3r::Result<Vec<TrackPoint>> {
                if stream.tracker.is_none() {
                    stream.tracker = Some(PointTracker::new(
                        net,
                        (w as u32, h as u32),
                        &stream.queries,
                        opts,
                    )?);
                }
                let tr = stream.tracker.as_mut().expect("just set");
                let t = tr.push_frame(&view)?;
                Ok(tr.frame(t).expect("the newest frame is kept").to_vec())
            })
            .map_err(py_err)?;
        let n = points.len();
        Arrays::new(n, 1, |i, _| points[i], opts.three_d).into_py(py, true)
    }

    /// Streaming: every frame's points so far ([N, T, ...]; NaN / not visible where a query's
    /// frame has not arrived); with the Viterbi decoder, decoded once every query frame has
    /// arrived.
    fn result(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let guard = self.stream.lock().map_err(|_| poisoned())?;
        let stream = guard
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("no stream: call start(queries) first"))?;
        let three_d = self.model.options().three_d;
        match &stream.tracker {
            Some(tr) if tr.first_kept_frame() > 0 => Err(PyValueError::new_err(format!(
                "the points of frames 0..{} were dropped (start(..., history={})): \
                 keep push_frame's results, or start without history",
                tr.first_kept_frame(),
                stream.history.unwrap_or(0)
            ))),
            // Decoded (the Viterbi path, or with a lag the stream's end) once every query's
            // frame has arrived; before that the points as they stand.
            Some(tr) => match tr.tracks() {
                Ok(tracks) => Arrays::new(
                    tr.num_queries(),
                    tr.num_frames(),
                    |i, t| tracks.get(i, t),
                    three_d,
                ),
                Err(_) => Arrays::new(
                    tr.num_queries(),
                    tr.num_frames(),
                    |i, t| tr.frame(t).expect("no frame dropped")[i],
                    three_d,
                ),
            }
            .into_py(py, false),
            None => Arrays::new(stream.queries.len(), 0, |_, _| TrackPoint::PENDING, three_d)
                .into_py(py, false),
        }
    }

    /// Streaming: frames pushed so far (0 without a stream).
    fn num_frames(&self) -> PyResult<usize> {
        let guard = self.stream.lock().map_err(|_| poisoned())?;
        Ok(guard
            .as_ref()
            .and_then(|s| s.tracker.as_ref())
            .map_or(0, PointTracker::num_frames))
    }
}

fn poisoned() -> PyErr {
    PyRuntimeError::new_err("the tracker's stream failed earlier (a worker panicked)")
}

/// TAP-Vid metrics of one video (tapnet's `compute_tapvid_metrics`), as a JSON object string.
#[pyfunction]
#[pyo3(signature = (query_points, gt_occluded, gt_tracks, pred_occluded, pred_tracks, query_mode="first"))]
fn tapvid_metrics(
    query_points: PyReadonlyArray2<f32>,
    gt_occluded: PyReadonlyArray2<bool>,
    gt_tracks: PyReadonlyArray3<f32>,
    pred_occluded: PyReadonlyArray2<bool>,
    pred_tracks: PyReadonlyArray3<f32>,
    query_mode: &str,
) -> PyResult<String> {
    let m = metrics::tapvid_metrics(
        query_points.as_array(),
        gt_occluded.as_array(),
        gt_tracks.as_array(),
        pred_occluded.as_array(),
        pred_tracks.as_array(),
        parse_mode(query_mode)?,
    )
    .map_err(py_err)?;
    serde_json::to_string(&m).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

fn open_dataset(path: &std::path::Path, format: &str) -> PyResult<Box<dyn data::Dataset>> {
    let f = Format::from_str(format, true).map_err(|_| {
        PyValueError::new_err(format!(
            "format `{format}`: give auto, tapvid-pickle, kinetics, egopoints, pointodyssey, \
             tapvid3d or synth"
        ))
    })?;
    data::open(path, f).map_err(py_err)
}

/// `eval --3d`'s options from the Python arguments (`lift`: None, "gt-depth" or "pointmap";
/// the pointmap lift loads `dir`'s pointmap graph).
fn options_3d(
    scaling: &str,
    lift: Option<&str>,
    dir: Option<&std::path::Path>,
) -> PyResult<three_d::Options3d> {
    let scaling = Scaling::from_str(scaling, true).map_err(|_| {
        PyValueError::new_err(format!(
            "scaling `{scaling}`: give median, mean, none, per-trajectory, median-on-queries or \
             reproduce-2d"
        ))
    })?;
    let lifting = match lift {
        None => three_d::Lifting::Tracker,
        Some("gt-depth") => three_d::Lifting::GroundTruthDepth,
        Some("pointmap") => {
            let dir = match dir {
                Some(d) => d.to_path_buf(),
                None => default_dir(None)?,
            };
            let net = Network::load_with(
                &Bundle::open(&dir).map_err(py_err)?,
                LoadOptions {
                    pointmap: true,
                    ..Default::default()
                },
            )
            .map_err(py_err)?;
            three_d::Lifting::Pointmap(std::sync::Arc::new(net))
        }
        Some(other) => {
            return Err(PyValueError::new_err(format!(
                "lift `{other}`: give None (the tracker's own 3D), \"gt-depth\" or \"pointmap\""
            )))
        }
    };
    Ok(three_d::Options3d { scaling, lifting })
}

/// `pointst3r eval` on one shard with the model tracker: the report as a JSON string. With
/// `three_d`, the 3D scores too (`eval --3d`; the report's `3d` entries). `decode` as `eval
/// --decode` (Viterbi by default, as `pointst3r eval`).
#[pyfunction]
#[pyo3(signature = (dataset, shard=(0, 1), write_predictions=None, model=None, precision=None,
    threads=None, query_mode="first", format="auto", three_d=false, scaling="median", lift=None,
    decode="viterbi", viterbi_k=None, viterbi_sigma=None, viterbi_cap=None,
    viterbi_temperature=None, viterbi_occluded_motion=None, viterbi_lag=None,
    viterbi_stay=None))]
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    dataset: PathBuf,
    shard: (usize, usize),
    write_predictions: Option<PathBuf>,
    model: Option<PathBuf>,
    precision: Option<String>,
    threads: Option<usize>,
    query_mode: &str,
    format: &str,
    three_d: bool,
    scaling: &str,
    lift: Option<String>,
    decode: &str,
    viterbi_k: Option<usize>,
    viterbi_sigma: Option<f32>,
    viterbi_cap: Option<f32>,
    viterbi_temperature: Option<f32>,
    viterbi_occluded_motion: Option<f32>,
    viterbi_lag: Option<usize>,
    viterbi_stay: Option<bool>,
) -> PyResult<String> {
    let decode = parse_decode(
        decode,
        viterbi_k,
        viterbi_sigma,
        viterbi_cap,
        viterbi_temperature,
        viterbi_occluded_motion,
        viterbi_stay,
        viterbi_lag,
    )?;
    let shard = Shard::new(shard.0, shard.1).map_err(py_err)?;
    let mode = parse_mode(query_mode)?;
    if let Some(p) = &write_predictions {
        if p.exists() {
            return Err(PyValueError::new_err(format!(
                "{}: exists; pointst3r does not overwrite files (remove it or pick another name)",
                p.display()
            )));
        }
    }
    let ds = open_dataset(&dataset, format)?;
    let dir = match model {
        Some(d) => d,
        None => default_dir(precision.as_deref())?,
    };
    let mut opts = TrackerOptions {
        decode,
        lag: viterbi_lag,
        ..TrackerOptions::default()
    };
    if let Some(n) = threads.filter(|&n| n > 0) {
        opts.threads = n;
    }
    let opts_3d = if three_d {
        opts.three_d = lift.is_none();
        Some(options_3d(scaling, lift.as_deref(), Some(&dir))?)
    } else {
        if lift.is_some() {
            return Err(PyValueError::new_err("lift needs three_d=True"));
        }
        None
    };
    py.detach(|| -> pointst3r::Result<String> {
        let mut tracker = ModelTracker::load(&Bundle::open(&dir)?, opts)?;
        let mut writer = write_predictions
            .as_deref()
            .map(PredictionWriter::create)
            .transpose()?;
        let report = eval::evaluate_with(
            ds.as_ref(),
            &mut tracker,
            mode,
            shard,
            opts_3d.as_ref(),
            writer.as_mut(),
            &mut |_| {},
        )?;
        if let Some(w) = writer {
            w.finish()?;
        }
        Ok(report.to_json())
    })
    .map_err(py_err)
}

/// `pointst3r eval --predictions A B ...`: scores prediction files that together hold every
/// video once; the report as a JSON string.
/// With `three_d`, the 3D scores too: the files' own `tracks_3d`, or lifted (`lift`
/// "gt-depth" or "pointmap", the latter with `model`'s pointmap, the committed model by default).
#[pyfunction]
#[pyo3(signature = (dataset, predictions, query_mode="first", format="auto", three_d=false,
    scaling="median", lift=None, model=None))]
#[allow(clippy::too_many_arguments)]
fn score(
    py: Python<'_>,
    dataset: PathBuf,
    predictions: Vec<PathBuf>,
    query_mode: &str,
    format: &str,
    three_d: bool,
    scaling: &str,
    lift: Option<String>,
    model: Option<PathBuf>,
) -> PyResult<String> {
    let mode = parse_mode(query_mode)?;
    let ds = open_dataset(&dataset, format)?;
    let opts_3d = if three_d {
        Some(options_3d(scaling, lift.as_deref(), model.as_deref())?)
    } else {
        if lift.is_some() {
            return Err(PyValueError::new_err("lift needs three_d=True"));
        }
        None
    };
    py.detach(|| {
        eval::score_predictions_with(
            ds.as_ref(),
            &predictions,
            mode,
            Shard::ALL,
            opts_3d.as_ref(),
            &mut |_| {},
        )
        .map(|r| r.to_json())
    })
    .map_err(py_err)
}

/// Number of videos in a dataset (to size a sharded run).
#[pyfunction]
#[pyo3(signature = (dataset, format="auto"))]
fn dataset_len(dataset: PathBuf, format: &str) -> PyResult<usize> {
    Ok(open_dataset(&dataset, format)?.len())
}

/// Every frame of a folder of JPEG/PNG images (name order) or a video file (via ffmpeg), decoded
/// as `pointst3r track` decodes them (JPEG byte-identical to Pillow): uint8 [T, H, W, 3].
#[pyfunction]
fn read_frames(py: Python<'_>, path: PathBuf) -> PyResult<Py<PyAny>> {
    let (data, t, (w, h)) = py
        .detach(|| -> pointst3r::Result<(Vec<u8>, usize, (u32, u32))> {
            let src = FrameSource::open(&path)?;
            let size = src.size();
            let mut data = Vec::new();
            let mut t = 0;
            for f in src.frames()? {
                let f = f?;
                if f.dimensions() != size {
                    return Err(pointst3r::Error::Invalid(format!(
                        "{}: frame {t} is {}x{}, the first is {}x{}",
                        path.display(),
                        f.width(),
                        f.height(),
                        size.0,
                        size.1
                    )));
                }
                data.extend_from_slice(f.as_raw());
                t += 1;
            }
            Ok((data, t, size))
        })
        .map_err(py_err)?;
    Ok(PyArray1::from_vec(py, data)
        .reshape([t, h as usize, w as usize, 3])?
        .into_any()
        .unbind())
}

/// The package's own `models` folder (a wheel's bundles), set once by `__init__.py`.
static PACKAGE_MODELS: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

/// Where the package's own bundles are (`<package>/models`): searched first for the default
/// model, before the library's places ([`bundle::default_roots`]).
#[pyfunction]
fn _set_package_models(dir: PathBuf) {
    let _ = PACKAGE_MODELS.set(dir);
}

/// The default bundle folder: `$POINTST3R_MODEL` (fp32), the package's own data, then the
/// library's places (beside the executable, its prefix, `./models`, the source tree).
fn default_dir(precision: Option<&str>) -> PyResult<PathBuf> {
    let mut roots: Vec<PathBuf> = PACKAGE_MODELS.get().cloned().into_iter().collect();
    roots.extend(bundle::default_roots());
    bundle::default_dir_in(precision, &roots).map_err(py_err)
}

/// The committed default model folder at `precision` (fp32, fp16, int8).
#[pyfunction]
#[pyo3(signature = (precision=None))]
fn default_model(precision: Option<String>) -> PyResult<PathBuf> {
    default_dir(precision.as_deref())
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Tracker>()?;
    m.add_function(wrap_pyfunction!(tapvid_metrics, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(score, m)?)?;
    m.add_function(wrap_pyfunction!(dataset_len, m)?)?;
    m.add_function(wrap_pyfunction!(default_model, m)?)?;
    m.add_function(wrap_pyfunction!(_set_package_models, m)?)?;
    m.add_function(wrap_pyfunction!(read_frames, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
