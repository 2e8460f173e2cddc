"""pointst3r: track any point through a video on a small CPU (PointSt3R on the Rust runtime).

numpy in, numpy out::

    import numpy as np, pointst3r
    tracker = pointst3r.Tracker()                    # the committed default model, fp32
    video = ...                                      # uint8 [T, H, W, 3]
    queries = np.array([[0, 120.0, 80.0]])           # (t, x, y), raster pixels
    tracks, visible, scores = tracker.track(video, queries)   # [N, T, 2], [N, T], [N, T]

Coordinates are raster pixels of the frames ((0, 0) is the top-left corner of the top-left
pixel). Frames of any size are resized to the network's input inside the library; the video is
read in place when it is a C-contiguous uint8 array (otherwise one contiguous copy is made).
The GIL is released while frames are processed, so other Python threads run meanwhile.

Errors: ``ValueError`` for bad shapes, dtypes and values (with the library's message),
``FileNotFoundError`` for a missing model bundle or dataset, ``OSError`` for other file errors.
"""

from __future__ import annotations

import json
import os
from typing import Optional, Sequence, Tuple, Union

import numpy as np

from . import _native

__version__ = _native.__version__

# A wheel carries the default bundles in the package (`pointst3r/share/pointst3r/models/`,
# beside its `pointst3r/bin/pointst3r`; scripts/wheel.sh): searched first, before the places
# the library looks (beside the executable, ./models, the source tree the package was built
# from).
_native._set_package_models(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), "share", "pointst3r", "models")
)

__all__ = [
    "Tracker",
    "default_model",
    "queries_from_tapnet",
    "tapvid_metrics",
    "evaluate",
    "score",
    "dataset_len",
    "read_frames",
]

PathLike = Union[str, "os.PathLike[str]"]

_PRECISIONS = ("fp32", "fp16", "int8")


def _video(video) -> np.ndarray:
    v = np.asarray(video)
    if v.dtype != np.uint8:
        raise ValueError(f"video: dtype {v.dtype}, expected uint8 RGB frames")
    if v.ndim != 4 or v.shape[3] != 3:
        raise ValueError(f"video: shape {v.shape}, expected [T, H, W, 3] (RGB)")
    if min(v.shape[:3]) == 0:
        raise ValueError(f"video: shape {v.shape} holds no pixels")
    return np.ascontiguousarray(v)


def _frame(frame) -> np.ndarray:
    f = np.asarray(frame)
    if f.dtype != np.uint8:
        raise ValueError(f"frame: dtype {f.dtype}, expected uint8 RGB")
    if f.ndim != 3 or f.shape[2] != 3:
        raise ValueError(f"frame: shape {f.shape}, expected [H, W, 3] (RGB)")
    if min(f.shape[:2]) == 0:
        raise ValueError(f"frame: shape {f.shape} holds no pixels")
    return np.ascontiguousarray(f)


def _queries(queries) -> np.ndarray:
    q = np.asarray(queries)
    if q.dtype == np.bool_ or not (
        np.issubdtype(q.dtype, np.integer) or np.issubdtype(q.dtype, np.floating)
    ):
        raise ValueError(f"queries: dtype {q.dtype}, expected numbers (t, x, y)")
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"queries: shape {q.shape}, expected [N, 3] rows of (t, x, y)")
    return np.ascontiguousarray(q, dtype=np.float32)


def queries_from_tapnet(query_points, height: int, width: int) -> np.ndarray:
    """tapnet's query points, (t, y, x) with y and x normalised to [0, 1] (divided by the
    frame's height and width), as our (t, x, y) raster pixels of `height` x `width` frames."""
    qp = np.asarray(query_points, dtype=np.float64)
    if qp.ndim != 2 or qp.shape[1] != 3:
        raise ValueError(f"query_points: shape {qp.shape}, expected [N, 3] rows of (t, y, x)")
    out = np.empty_like(qp, dtype=np.float32)
    out[:, 0] = qp[:, 0]
    out[:, 1] = qp[:, 2] * width
    out[:, 2] = qp[:, 1] * height
    return out


class Tracker:
    """A loaded model, tracking queries through whole videos (`track`) or streamed frames
    (`start`, `push_frame`, `result`).

    model: a bundle folder (holding model.json); None for the committed default model at
    `precision` ("fp32", "fp16" or "int8"; `$POINTST3R_MODEL` overrides fp32's folder).
    threads: frame pairs decoded at once (None: the number of cores). three_d: also return each
    point's 3D position in its query frame's camera (runs the pointmap graph). refine: sub-pixel
    refinement of each match (off in the paper's procedure).
    decode: "argmax" (the paper's: each frame's best match on its own) or "viterbi" (a path
    through each query's best local maxima along the video; README "Decoding"), with its
    parameters viterbi_k (candidates per frame), viterbi_sigma (motion scale, px at 256 wide),
    viterbi_cap (largest step, px at 256 wide), viterbi_temperature and viterbi_occluded_motion
    (the share of the motion cost a step into or out of a frame called occluded pays, 0 to 1)
    and viterbi_stay (the query's own position among every frame's candidates, `--viterbi-stay`;
    on by default) (None: the defaults of `pointst3r track --decode viterbi`). With "viterbi", `push_frame` returns each frame's
    provisional (argmax) points and `track` / `result` the path; viterbi_lag=L streams instead
    (fixed-lag smoothing, `track --lag L`): frame t's points are final once frame t + L has
    been pushed (`frame`), memory bounded by L (a `history` longer than L may be given).
    """

    def __init__(
        self,
        model: Optional[PathLike] = None,
        precision: str = "fp32",
        threads: Optional[int] = None,
        three_d: bool = False,
        refine: bool = False,
        decode: str = "argmax",
        viterbi_k: Optional[int] = None,
        viterbi_sigma: Optional[float] = None,
        viterbi_cap: Optional[float] = None,
        viterbi_temperature: Optional[float] = None,
        viterbi_lag: Optional[int] = None,
        viterbi_occluded_motion: Optional[float] = None,
        viterbi_stay: Optional[bool] = None,
    ):
        if precision not in _PRECISIONS:
            raise ValueError(f"precision {precision!r}: give one of {', '.join(_PRECISIONS)}")
        if model is not None and precision != "fp32":
            raise ValueError(
                "give either model (a bundle folder) or precision (of the committed model)"
            )
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads {threads!r}: give a whole number >= 1, or None")
        self._t = _native.Tracker(
            None if model is None else os.fspath(model),
            None if model is not None else precision,
            threads,
            bool(three_d),
            bool(refine),
            decode,
            viterbi_k,
            viterbi_sigma,
            viterbi_cap,
            viterbi_temperature,
            viterbi_occluded_motion,
            viterbi_lag,
            None if viterbi_stay is None else bool(viterbi_stay),
        )

    @property
    def model_dir(self) -> str:
        return os.fspath(self._t.model_dir)

    @property
    def name(self) -> str:
        return self._t.name

    @property
    def input_size(self) -> Tuple[int, int]:
        """(width, height) of the network's input."""
        return self._t.input_size

    @property
    def three_d(self) -> bool:
        return self._t.three_d

    @property
    def decode(self) -> str:
        """"argmax" or "viterbi"."""
        return self._t.decode

    def track(self, video, queries):
        """Tracks `queries` ([N, 3] of (t, x, y): the frame each starts in and the point, raster
        pixels) through `video` (uint8 [T, H, W, 3]).

        Returns (tracks float32 [N, T, 2] of (x, y), visible bool [N, T], scores float32
        [N, T]) and, with three_d, xyz float32 [N, T, 3] as a fourth array.
        """
        return self._t.track(_video(video), _queries(queries))

    def track_tapnet(self, video, query_points):
        """tapnet's conventions: `query_points` [N, 3] of (t, y, x) normalised to [0, 1];
        returns (tracks float32 [N, T, 2] of (x, y) normalised, occluded bool [N, T])."""
        v = _video(video)
        t, h, w = v.shape[:3]
        tracks, visible, _ = self._t.track(v, queries_from_tapnet(query_points, h, w))[:3]
        tracks = tracks / np.array([w, h], dtype=np.float32)
        return tracks.astype(np.float32), ~visible

    def start(self, queries, history=None, lookback=None) -> None:
        """Starts a stream for `queries` ([N, 3] of (t, x, y)); a stream in progress ends.
        `history`: frames of points kept once every query frame has arrived (None: all, so
        `result` can return them; a number keeps memory flat on endless streams).
        `lookback`: lets `add_queries` start points while streaming, each tracked back through
        up to that many earlier frames (their encoder tokens are kept: about 196 KB a frame
        for the small model); with a lookback `queries` may have no rows."""
        self._t.start(_queries(queries), history, lookback)

    def add_queries(self, points):
        """Adds queries at `points` ([M, 2] of (x, y), raster pixels) of the newest frame
        pushed: tracked back through the stream's `lookback` frames at once, and forward from
        the next frame. Returns their slots (list of M ints): the row of each in
        `push_frame`'s and `result`'s arrays, reusing removed queries' slots first."""
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points: shape {p.shape}, expected [M, 2] rows of (x, y)")
        return self._t.add_queries(np.ascontiguousarray(p, dtype=np.float32))

    def remove_queries(self, slots) -> None:
        """Stops tracking the queries in `slots` (ints from `add_queries`, or the rows of the
        queries given to `start`). From the next frame their rows read NaN until the slot is
        reused; with the Viterbi decoder their points so far are decoded now."""
        self._t.remove_queries([int(s) for s in slots])

    @property
    def stream_queries(self) -> np.ndarray:
        """The query (t, x, y) in each slot of the stream ([N, 3] float32; NaN rows for
        removed queries)."""
        return np.array(self._t.stream_queries(), dtype=np.float32).reshape(-1, 3)

    def push_frame(self, frame):
        """Pushes the stream's next frame (uint8 [H, W, 3], all of one size). Returns its points:
        (xy float32 [N, 2], visible bool [N], scores float32 [N][, xyz [N, 3]]); a query whose
        frame has not arrived reads NaN. When the frame is some queries' query frame, those are
        also tracked back through the earlier frames (see `result`). Rows are slots: the
        queries given to `start` in order, then those `add_queries` placed (a removed query's
        row reads NaN until its slot is reused)."""
        return self._t.push_frame(_frame(frame))

    def result(self):
        """Every streamed frame's points so far, as `track` returns them (ValueError when a
        `history` dropped some)."""
        return self._t.result()

    @property
    def num_frames(self) -> int:
        """Frames pushed to the stream so far."""
        return self._t.num_frames()


def read_frames(path: PathLike) -> np.ndarray:
    """Every frame of a folder of JPEG/PNG images (file-name order) or of a video file (decoded
    by an installed ffmpeg), as `pointst3r track` decodes them (JPEG byte-identical to
    Pillow's decoder): uint8 [T, H, W, 3]."""
    return _native.read_frames(os.fspath(path))


def default_model(precision: str = "fp32") -> str:
    """The committed default model's folder at `precision`."""
    return os.fspath(_native.default_model(precision))


def tapvid_metrics(
    query_points,
    gt_occluded,
    gt_tracks,
    pred_occluded,
    pred_tracks,
    query_mode: str = "first",
) -> dict:
    """tapnet's `compute_tapvid_metrics` for one video: query_points [N, 3] (t, y, x) and
    tracks [N, T, 2] (x, y) in pixels of the evaluation resolution (tapnet: 256x256),
    occlusion bool [N, T]. Returns {"average_jaccard": ..., "average_pts_within_thresh": ...,
    "occlusion_accuracy": ..., ...} as fractions."""
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    b = lambda a: np.ascontiguousarray(a, dtype=np.bool_)  # noqa: E731
    return json.loads(
        _native.tapvid_metrics(
            f32(query_points), b(gt_occluded), f32(gt_tracks), b(pred_occluded),
            f32(pred_tracks), query_mode,
        )
    )


def evaluate(
    dataset: PathLike,
    shard: Tuple[int, int] = (0, 1),
    write_predictions: Optional[PathLike] = None,
    model: Optional[PathLike] = None,
    precision: Optional[str] = None,
    threads: Optional[int] = None,
    query_mode: str = "first",
    format: str = "auto",
    three_d: bool = False,
    scaling: str = "median",
    lift: Optional[str] = None,
    decode: str = "viterbi",
    viterbi_k: Optional[int] = None,
    viterbi_sigma: Optional[float] = None,
    viterbi_cap: Optional[float] = None,
    viterbi_temperature: Optional[float] = None,
    viterbi_occluded_motion: Optional[float] = None,
    viterbi_lag: Optional[int] = None,
    viterbi_stay: Optional[bool] = None,
) -> dict:
    """`pointst3r eval --shard K/N` with the model tracker: evaluates videos K, K+N, ... of
    `dataset` and returns the report (as `eval --json` writes it). `write_predictions` saves
    the shard's predictions for `score`. `decode` and the `viterbi_*` parameters are `eval
    --decode` and its `--viterbi-*` / `--lag` flags: "viterbi" by default, as `pointst3r eval`
    (the `Tracker` class keeps the library's default, the paper's "argmax").

    With `three_d=True` (`eval --3d`) the report also holds the 3D scores under tapnet's
    TAP-Vid-3D protocol and the paper's (entries `"3d"`: per video and `report["3d"]["mean"]`,
    each with `"tapnet"` and `"pointst3r"` metrics): the model's own 3D positions, or its 2D
    tracks lifted with `lift="gt-depth"` (the ground truth's depth, an upper bound) or
    `lift="pointmap"`. `scaling` is tapnet's (median, mean, none, per-trajectory, ...)."""
    return json.loads(
        _native.evaluate(
            os.fspath(dataset), tuple(shard),
            None if write_predictions is None else os.fspath(write_predictions),
            None if model is None else os.fspath(model), precision, threads, query_mode, format,
            three_d, scaling, lift, decode, viterbi_k, viterbi_sigma, viterbi_cap,
            viterbi_temperature, viterbi_occluded_motion, viterbi_lag,
            None if viterbi_stay is None else bool(viterbi_stay),
        )
    )


def score(
    dataset: PathLike,
    predictions: Sequence[PathLike],
    query_mode: str = "first",
    format: str = "auto",
    three_d: bool = False,
    scaling: str = "median",
    lift: Optional[str] = None,
    model: Optional[PathLike] = None,
) -> dict:
    """Scores prediction files (e.g. one per shard) that together hold every video of
    `dataset` exactly once; missing, duplicated or unknown videos raise ValueError.

    With `three_d=True`, the 3D scores too: the files' `<video>/tracks_3d`, or their 2D tracks
    lifted (`lift="gt-depth"`, or `lift="pointmap"` with `model`'s pointmap)."""
    if isinstance(predictions, (str, os.PathLike)):
        predictions = [predictions]
    return json.loads(
        _native.score(
            os.fspath(dataset), [os.fspath(p) for p in predictions], query_mode, format,
            three_d, scaling, lift, None if model is None else os.fspath(model),
        )
    )


def dataset_len(dataset: PathLike, format: str = "auto") -> int:
    """Number of videos in a dataset."""
    return _native.dataset_len(os.fspath(dataset), format)
