"""Evaluation from Python: a tapnet-style loop, shards merged, and a Dask fan-out."""

import json
import pickle

import numpy as np
import pytest

import pointst3r

from conftest import DAVIS, run_cli


def sample_queries_first(occluded, points):
    """tapnet's `first` query mode: each track once, at its first visible frame, as
    (t, y, x) normalised; tracks never visible are dropped."""
    visible = ~occluded
    keep = visible.any(axis=1)
    t = visible[keep].argmax(axis=1)
    p = points[keep][np.arange(len(t)), t]
    return np.stack([t, p[:, 1], p[:, 0]], axis=1), keep


def test_tapnet_style_loop_equals_eval():
    """The README's loop: numpy arrays from a TAP-Vid pickle, tracked, scored at 256x256."""
    data = pickle.load(open(DAVIS, "rb"))

    def loop(tracker):
        scores = []
        for name, v in data.items():
            qp, keep = sample_queries_first(v["occluded"], v["points"])
            tracks, occluded = tracker.track_tapnet(v["video"], qp)
            s = np.array([1, 256, 256], dtype=np.float32)
            scores.append(pointst3r.tapvid_metrics(
                qp * s, v["occluded"][keep], v["points"][keep] * 256, occluded, tracks * 256))
        return {k: np.mean([m[k] for m in scores]) for k in scores[0]}

    keys = ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy")
    # The Tracker's default is the paper's argmax; evaluate's is `pointst3r eval`'s, Viterbi.
    mean = loop(pointst3r.Tracker(threads=2))
    report = pointst3r.evaluate(DAVIS, threads=2, decode="argmax")
    for k in keys:
        assert mean[k] == pytest.approx(report["mean"][k], abs=1e-6), k
    assert [v["name"] for v in report["videos"]] == list(data)
    mean_v = loop(pointst3r.Tracker(threads=2, decode="viterbi"))
    report_v = pointst3r.evaluate(DAVIS, threads=2)
    for k in keys:
        assert mean_v[k] == pytest.approx(report_v["mean"][k], abs=1e-6), k
    with pytest.raises(ValueError, match="viterbi"):
        pointst3r.evaluate(DAVIS, decode="argmax", viterbi_lag=2)


def test_shards_merge_to_the_whole(tmp_path):
    whole = pointst3r.evaluate(DAVIS, threads=1)
    n = pointst3r.dataset_len(DAVIS)
    assert n == 2
    files = []
    for k in range(n):
        p = tmp_path / f"shard-{k}.npz"
        r = pointst3r.evaluate(DAVIS, shard=(k, n), write_predictions=p, threads=1)
        assert r["shard"] == f"{k}/{n}" and len(r["videos"]) == 1
        files.append(p)
    merged = pointst3r.score(DAVIS, files)
    assert merged["mean"] == whole["mean"]
    # The CLI merges the same files to the same numbers.
    j = tmp_path / "cli.json"
    run_cli("eval", "--dataset", DAVIS, "--predictions", *files, "--json", j)
    import json

    assert json.loads(j.read_text())["mean"] == whole["mean"]
    # A shard written by the CLI (`eval --shard`, as the Slurm script runs it) merges with one
    # written from Python.
    cli_shard = tmp_path / "cli-shard-1.npz"
    run_cli("eval", "--dataset", DAVIS, "--shard", "1/2", "--threads", "1",
            "--write-predictions", cli_shard)
    assert pointst3r.score(DAVIS, [files[0], cli_shard])["mean"] == whole["mean"]
    with pytest.raises(ValueError, match="missing: `car`"):
        pointst3r.score(DAVIS, files[:1])
    with pytest.raises(ValueError, match="more than one file"):
        pointst3r.score(DAVIS, files + files[:1])
    with pytest.raises(ValueError, match="shard 2/2"):
        pointst3r.evaluate(DAVIS, shard=(2, 2))
    with pytest.raises(ValueError, match="exists"):
        pointst3r.evaluate(DAVIS, shard=(0, 2), write_predictions=files[0])
    with pytest.raises(FileNotFoundError):
        pointst3r.score(DAVIS, [tmp_path / "nope.npz"])


def test_dask_local_cluster(tmp_path):
    """python/examples/dask_eval.py on a LocalCluster of 2 worker processes."""
    import distributed
    import runpy
    import sys

    example = pointst3r_examples() / "dask_eval.py"
    out = tmp_path / "preds"
    argv = sys.argv
    sys.argv = [str(example), str(DAVIS), "--out", str(out), "--workers", "2", "--shards", "2"]
    try:
        ns = runpy.run_path(str(example), run_name="not_main")
        report = ns["main"]()
    finally:
        sys.argv = argv
    assert sorted(p.name for p in out.iterdir()) == ["shard-0-of-2.npz", "shard-1-of-2.npz"]
    whole = pointst3r.evaluate(DAVIS, threads=1)
    assert report["mean"] == whole["mean"]
    assert distributed.__version__


def pointst3r_examples():
    from conftest import ROOT

    return ROOT / "python" / "examples"


TAPVID3D = DAVIS.parents[1] / "tapvid3d"


def test_three_d_scores_equal_the_cli(tmp_path):
    """`eval --3d` from Python: the 3D means equal the command line's, for the model's own 3D
    positions and for lifted predictions read back with `score(three_d=True)`."""
    js = tmp_path / "cli.json"
    run_cli("eval", "--dataset", TAPVID3D, "--3d", "--threads", "2", "--json", js)
    cli = json.loads(js.read_text())
    report = pointst3r.evaluate(TAPVID3D, threads=2, three_d=True)
    assert report["queries"] == "dataset"
    for proto in ("tapnet", "pointst3r"):
        for k, v in cli["3d"]["mean"][proto].items():
            assert report["3d"]["mean"][proto][k] == pytest.approx(v, abs=1e-9, nan_ok=True), k
    # Static tracks lifted with the ground truth's depth, written and scored again.
    pred = tmp_path / "static.npz"
    js2 = tmp_path / "static.json"
    run_cli("eval", "--dataset", TAPVID3D, "--tracker", "static", "--3d", "--lift", "gt-depth",
            "--write-predictions", pred, "--json", js2)
    lifted = json.loads(js2.read_text())
    assert lifted["3d"]["lifting"] == "gt-depth"
    again = pointst3r.score(TAPVID3D, [pred], three_d=True)
    assert again["3d"]["mean"] == lifted["3d"]["mean"]
    with np.load(pred) as z:
        assert z["clip_a/tracks_3d"].shape == z["clip_a/tracks"].shape[:2] + (3,)
    with pytest.raises(ValueError, match="lift"):
        pointst3r.score(TAPVID3D, [pred], lift="gt-depth")
