"""The Python package: tracks equal the CLI's, streaming equals batch, bad input raises."""

import pathlib
import shutil
import subprocess
import threading

import numpy as np
import pytest

import pointst3r

from conftest import CLIP, ROOT, run_cli
from conftest import cli as cli_path


def test_default_model_is_found():
    # A wheel's own bundles come first (scripts/wheel.sh), else the source tree's.
    d = pointst3r.default_model()
    own = pathlib.Path(pointst3r.__file__).parent / "share" / "pointst3r" / "models"
    want = own if own.is_dir() else ROOT / "models"
    assert (want / "pointst3r-small").samefile(d)
    assert pointst3r.default_model("int8").endswith("pointst3r-small-int8")


def test_tracks_equal_the_cli(tmp_path, tracker, clip_frames, clip_queries):
    video, names = clip_frames
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in names:
        shutil.copy(CLIP / n, frames / n)
    out = tmp_path / "cli.npz"
    # The Tracker's default is the library's (the paper's argmax); the CLI's is Viterbi.
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "argmax", "--out", out)
    cli = np.load(out)
    tracks, visible, scores = tracker.track(video, clip_queries)
    assert tracks.dtype == np.float32 and tracks.shape == (12, 6, 2)
    assert visible.dtype == np.bool_ and visible.shape == (12, 6)
    assert scores.dtype == np.float32 and scores.shape == (12, 6)
    np.testing.assert_array_equal(tracks, cli["tracks"])
    np.testing.assert_array_equal(visible, cli["visible"])
    np.testing.assert_array_equal(scores, cli["scores"])
    # The points move (a tracker that did nothing would fail here).
    assert np.abs(tracks[:, 5] - tracks[:, 0]).max() > 5


def test_read_frames_decodes_like_pillow(tmp_path, clip_frames):
    video, names = clip_frames
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in names:
        shutil.copy(CLIP / n, frames / n)
    got = pointst3r.read_frames(frames)
    assert got.dtype == np.uint8 and got.shape == video.shape
    np.testing.assert_array_equal(got, video)
    with pytest.raises(FileNotFoundError, match="nope"):
        pointst3r.read_frames(tmp_path / "nope")


def test_example_script_runs():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, str(ROOT / "python/examples/track_clip.py")],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "12 points through 32 frames of 512x384" in r.stdout
    assert r.stdout.count("query ") == 12


def test_streaming_equals_batch(tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    # Two queries start later: they are tracked back when their frame arrives.
    q = clip_queries.copy()
    q[3, 0] = 2
    q[7, 0] = 5
    batch = tracker.track(video, q)
    tracker.start(q)
    for t, frame in enumerate(video):
        xy, vis, sc = tracker.push_frame(frame)
        assert xy.shape == (12, 2) and vis.shape == (12,) and sc.shape == (12,)
        started = q[:, 0] <= t
        np.testing.assert_array_equal(xy[started], batch[0][started, t])
        np.testing.assert_array_equal(vis[started], batch[1][started, t])
        assert np.isnan(xy[~started]).all()
        assert tracker.num_frames == t + 1
    for a, b in zip(tracker.result(), batch):
        np.testing.assert_array_equal(a, b)
    # A bounded history: the same points frame by frame; result() says frames were dropped.
    tracker.start(q, history=2)
    for t, frame in enumerate(video):
        xy, vis, _ = tracker.push_frame(frame)
        started = q[:, 0] <= t
        np.testing.assert_array_equal(xy[started], batch[0][started, t])
        np.testing.assert_array_equal(vis[started], batch[1][started, t])
    with pytest.raises(ValueError, match="dropped"):
        tracker.result()


def test_streaming_add_and_remove_queries(tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    first = clip_queries[:4].copy()
    first[:, 0] = 0
    added = np.array([[100.0, 80.0], [300.0, 200.0], [420.0, 330.0]], dtype=np.float32)
    batch_first = tracker.track(video, first)
    later = np.concatenate([np.full((3, 1), 3, np.float32), added], axis=1)
    batch_added = tracker.track(video, later)
    tracker.start(first, lookback=2)
    for t, frame in enumerate(video):
        xy, vis, _ = tracker.push_frame(frame)
        if t == 3:
            # Tracked back through frames 1 and 2 at once, forward from here.
            assert tracker.add_queries(added) == [4, 5, 6]
            assert tracker.stream_queries[5].tolist() == [3.0, 300.0, 200.0]
        if t == 4:
            tracker.remove_queries([1])
            assert np.isnan(tracker.stream_queries[1]).all()
            with pytest.raises(ValueError, match="slot 1 holds no live query"):
                tracker.remove_queries([1])
    xy, vis, sc = tracker.result()
    assert xy.shape == (7, len(video), 2)
    np.testing.assert_array_equal(xy[[0, 2, 3]], batch_first[0][[0, 2, 3]])
    np.testing.assert_array_equal(xy[1, :5], batch_first[0][1, :5])
    assert np.isnan(xy[1, 5:]).all()
    np.testing.assert_array_equal(xy[4:, 1:], batch_added[0][:, 1:])
    np.testing.assert_array_equal(vis[4:, 1:], batch_added[1][:, 1:])
    assert np.isnan(xy[4:, 0]).all() and not vis[4:, 0].any()
    # The freed slot is reused; bad points and a stream without a lookback are refused.
    assert tracker.add_queries([[10.0, 10.0]]) == [1]
    with pytest.raises(ValueError, match="not finite"):
        tracker.add_queries([[np.nan, 10.0]])
    with pytest.raises(ValueError, match=r"\[M, 2\]"):
        tracker.add_queries([[1.0, 2.0, 3.0]])
    tracker.start(first)
    with pytest.raises(RuntimeError, match="frame pushed first"):
        tracker.add_queries(added)
    for frame in video[:2]:
        tracker.push_frame(frame)
    with pytest.raises(ValueError, match="lookback"):
        tracker.add_queries(added)
    # With a lookback a stream may start with no queries.
    tracker.start(np.zeros((0, 3), np.float32), lookback=0)
    tracker.push_frame(video[0])
    assert tracker.add_queries(added[:1]) == [0]
    xy, _, _ = tracker.push_frame(video[1])
    ref = tracker.track(video[:2], np.array([[0.0, 100.0, 80.0]], np.float32))
    np.testing.assert_array_equal(xy[0], ref[0][0, 1])


def test_non_contiguous_and_integer_inputs(tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    ref = tracker.track(video[:3], clip_queries)
    # A strided view of a bigger array (one copy inside), integer queries.
    padded = np.zeros((3, 384, 512, 4), dtype=np.uint8)
    padded[..., :3] = video[:3]
    got = tracker.track(padded[..., :3], clip_queries)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    tracks, _, _ = tracker.track(video[:2], np.array([[0, 100, 50]]))
    assert tracks[0, 0].tolist() == [100.0, 50.0]


def test_tapnet_query_points(tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    t, h, w = video.shape[:3]
    qp = np.stack([clip_queries[:, 0], clip_queries[:, 2] / h, clip_queries[:, 1] / w], axis=1)
    tracks, occluded = tracker.track_tapnet(video[:3], qp)
    ref, visible, _ = tracker.track(video[:3], pointst3r.queries_from_tapnet(qp, h, w))
    np.testing.assert_allclose(tracks * [w, h], ref, rtol=1e-6)
    np.testing.assert_array_equal(occluded, ~visible)


def test_gil_is_released(tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    done = threading.Event()
    result = {}

    def work():
        result["tracks"] = tracker.track(video[:4], clip_queries)
        done.set()

    th = threading.Thread(target=work)
    th.start()
    spins = 0
    while not done.is_set():
        spins += 1
    th.join()
    # With the GIL held through tracking this loop could not run until it ended.
    assert spins > 10_000, spins
    assert result["tracks"][0].shape == (12, 4, 2)


def test_bad_input_raises(tmp_path, tracker, clip_frames, clip_queries):
    video, _ = clip_frames
    q = clip_queries[:2]
    with pytest.raises(ValueError, match="dtype float32"):
        tracker.track(video.astype(np.float32), q)
    with pytest.raises(ValueError, match=r"shape \(6, 384, 512\)"):
        tracker.track(video[..., 0], q)
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        tracker.track(video[..., :2], q)
    with pytest.raises(ValueError, match="no pixels"):
        tracker.track(video[:0], q)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        tracker.track(video, q[:, :2])
    with pytest.raises(ValueError, match="dtype"):
        tracker.track(video, np.array([["a", "b", "c"]]))
    with pytest.raises(ValueError, match="no rows"):
        tracker.track(video, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="outside the 512x384 frame"):
        tracker.track(video, [[0, 600.0, 10.0]])
    with pytest.raises(ValueError, match="outside"):
        tracker.track(video, [[0, -1.0, 10.0]])
    with pytest.raises(ValueError, match="not finite"):
        tracker.track(video, [[0, np.nan, 10.0]])
    with pytest.raises(ValueError, match="the video has 6 frames"):
        tracker.track(video, [[6, 10.0, 10.0]])
    with pytest.raises(ValueError, match="not a whole number"):
        tracker.track(video, [[0.5, 10.0, 10.0]])
    with pytest.raises(ValueError, match="not a whole number"):
        tracker.track(video, [[-1, 10.0, 10.0]])
    # Streaming.
    fresh = pointst3r.Tracker(precision="int8", threads=1)
    with pytest.raises(RuntimeError, match="start"):
        fresh.push_frame(video[0])
    fresh.start(q)
    fresh.push_frame(video[0])
    with pytest.raises(ValueError, match="512x384"):
        fresh.push_frame(video[0, :100])
    with pytest.raises(ValueError, match="dtype"):
        fresh.push_frame(video[0].astype(np.int16))
    # Models.
    with pytest.raises(FileNotFoundError, match="nonexistent"):
        pointst3r.Tracker(model=tmp_path / "nonexistent")
    with pytest.raises(ValueError, match="precision"):
        pointst3r.Tracker(precision="fp64")
    with pytest.raises(ValueError, match="threads"):
        pointst3r.Tracker(threads=0)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="model.json"):
        pointst3r.Tracker(model=bad)
    # 3D needs nothing extra from the caller; it returns a fourth array.
    t3 = pointst3r.Tracker(three_d=True, threads=2)
    tracks, visible, scores, xyz = t3.track(video[:2], q)
    assert xyz.shape == (2, 2, 3) and np.isfinite(xyz[:, 1]).all()


def test_viterbi_decode_equals_the_cli(tmp_path, clip_frames, clip_queries):
    """decode="viterbi": the CLI's `--decode viterbi` tracks; one candidate is the argmax;
    streaming gives the provisional (argmax) points and `result()` the path."""
    video, names = clip_frames
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in names:
        shutil.copy(CLIP / n, frames / n)
    out = tmp_path / "cli.npz"
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "viterbi", "--out", out)
    cli = np.load(out)
    v = pointst3r.Tracker(threads=2, decode="viterbi")
    assert v.decode == "viterbi"
    tracks, visible, scores = v.track(video, clip_queries)
    np.testing.assert_array_equal(tracks, cli["tracks"])
    np.testing.assert_array_equal(visible, cli["visible"])
    np.testing.assert_array_equal(scores, cli["scores"])
    argmax = pointst3r.Tracker(threads=2).track(video, clip_queries)
    one = pointst3r.Tracker(threads=2, decode="viterbi", viterbi_k=1).track(video, clip_queries)
    for a, b in zip(argmax, one):
        np.testing.assert_array_equal(a, b)
    v.start(clip_queries)
    for t, frame in enumerate(video):
        xy, _, _ = v.push_frame(frame)
        np.testing.assert_array_equal(xy, argmax[0][:, t])
    np.testing.assert_array_equal(v.result()[0], tracks)
    # Streaming with a lag: the CLI's `--lag`.
    out2 = tmp_path / "cli_lag.npz"
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "viterbi", "--lag", "2", "--out", out2)
    lagged = pointst3r.Tracker(threads=2, decode="viterbi", viterbi_lag=2)
    np.testing.assert_array_equal(lagged.track(video, clip_queries)[0], np.load(out2)["tracks"])
    with pytest.raises(ValueError, match="viterbi"):
        pointst3r.Tracker(decode="viterbi", viterbi_k=0)
    with pytest.raises(ValueError, match="decode"):
        pointst3r.Tracker(decode="beam")
    with pytest.raises(ValueError, match="viterbi"):
        pointst3r.Tracker(viterbi_sigma=3.0)
    with pytest.raises(ValueError, match="occluded motion 1.5"):
        pointst3r.Tracker(decode="viterbi", viterbi_occluded_motion=1.5)
    with pytest.raises(ValueError, match="viterbi"):
        pointst3r.Tracker(viterbi_occluded_motion=0.0)
    # The occluded steps free again (the previous default): still a valid decoding, and the
    # CLI's with the same flag.
    out3 = tmp_path / "cli_free.npz"
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "viterbi", "--viterbi-occluded-motion", "0", "--out", out3)
    free = pointst3r.Tracker(threads=2, decode="viterbi", viterbi_occluded_motion=0.0)
    np.testing.assert_array_equal(free.track(video, clip_queries)[0], np.load(out3)["tracks"])
    bad = subprocess.run([str(cli_path()), "track", "--frames", str(frames), "--grid", "2", "--decode",
                          "viterbi", "--viterbi-occluded-motion", "2", "--out", tmp_path / "bad.npz"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "--viterbi-occluded-motion 2 is not in 0..=1" in bad.stderr
    assert not (tmp_path / "bad.npz").exists()
    # The query's own position among the candidates (on by default, as the CLI's): off is the
    # CLI's `--viterbi-stay false`, and a decoding parameter, refused with the argmax.
    out4 = tmp_path / "cli_nostay.npz"
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "viterbi", "--viterbi-stay", "false", "--out", out4)
    nostay = pointst3r.Tracker(threads=2, decode="viterbi", viterbi_stay=False)
    np.testing.assert_array_equal(nostay.track(video, clip_queries)[0], np.load(out4)["tracks"])
    stay = pointst3r.Tracker(threads=2, decode="viterbi", viterbi_stay=True)
    on = pointst3r.Tracker(threads=2, decode="viterbi")
    np.testing.assert_array_equal(stay.track(video, clip_queries)[0], on.track(video, clip_queries)[0])
    with pytest.raises(ValueError, match="viterbi"):
        pointst3r.Tracker(viterbi_stay=False)
