import json

import numpy as np
import pytest

from pointst3r_net.data import (DataError, SynthDataset, correspondences, feasible_strides, load_pair, make_view,
                                pair_targets, sample_pair)
from synth_fixture import write_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return SynthDataset(write_dataset(tmp_path_factory.mktemp("synth"), n_videos=2, T=12, W=64, H=48))


def _view(ds, vid, t, box=None, size=(64, 48)):
    a = ds.annotations(vid)
    rgb = ds.frame(vid, t)
    H, W = rgb.shape[:2]
    return make_view(rgb, a["depth"][t], a["object_id"][t], a["intrinsics"][t], a["extrinsics_w2c"][t],
                     a["object_poses"][t], box or (0, 0, W, H), *size)


def test_correspondences_match_colours(ds):
    """Visible correspondences (static and dynamic) land on pixels of the same texture colour."""
    vi, vj = _view(ds, "synth_0000", 1), _view(ds, "synth_0000", 7)
    tg = pair_targets(vi, vj, ds.rel, ds.abs)
    assert tg["mdyn"].any() and (~tg["mdyn"]).any()
    c1 = vi.rgb.reshape(-1, 3)[tg["m1"]].astype(float)
    c2 = vj.rgb.reshape(-1, 3)[tg["m2"]].astype(float)
    err = np.abs(c1 - c2).max(axis=1)
    for sel in (tg["mdyn"], ~tg["mdyn"]):
        assert np.median(err[sel]) < 25, np.median(err[sel])
    # sky pixels (no depth) are never supervised
    assert not tg["valid1"][0].all() and not tg["vis1"][~tg["valid1"]].any()
    # identical frames: every valid pixel maps to itself
    same = pair_targets(vi, vi, ds.rel, ds.abs)
    assert same["vis1"].sum() == same["valid1"].sum()
    assert np.array_equal(same["m1"], same["m2"])
    np.testing.assert_allclose(same["pts2"][same["valid2"]], same["pts1"][same["valid1"]], atol=1e-5)


def test_crop_keeps_geometry(ds):
    """A crop-and-resize view gives the same correspondences' colours."""
    vi = _view(ds, "synth_0001", 0, box=(8.3, 5.1, 56.3, 41.1), size=(64, 48))
    vj = _view(ds, "synth_0001", 5, box=(0, 0, 64, 48))
    tg = pair_targets(vi, vj, ds.rel, ds.abs)
    c1 = vi.rgb.reshape(-1, 3)[tg["m1"]].astype(float)
    c2 = vj.rgb.reshape(-1, 3)[tg["m2"]].astype(float)
    assert np.median(np.abs(c1 - c2).max(axis=1)) < 30


def test_stride_sampling():
    assert feasible_strides([10, 30, 50, 70, 90, 110, 130, 150, 170], 200) == [10, 30, 50, 70, 90, 110, 130, 150, 170]
    assert feasible_strides([10, 30, 50, 70, 90, 110, 130, 150, 170], 24)[-1] == 23
    rng = np.random.default_rng(0)
    strides = [abs(j - i) for i, j in (sample_pair(rng, 200, [10, 90, 170]) for _ in range(3000))]
    counts = np.array([strides.count(s) for s in (10, 90, 170)], float)
    np.testing.assert_allclose(counts / counts.sum(), np.array([10, 90, 170]) / 270, atol=0.03)


def test_load_pair_and_errors(ds, tmp_path):
    tg = load_pair(ds, np.random.default_rng(0), 64, 48, [10, 30], augment=True)
    assert tg["img1"].shape == (48, 64, 3) and tg["pts1"].shape == (48, 64, 3)
    assert tg["m1"].shape == tg["m2"].shape == tg["mdyn"].shape
    with pytest.raises(DataError, match="dataset.json"):
        SynthDataset(tmp_path)
    (tmp_path / "dataset.json").write_text('{"format": "other", "version": 1}')
    with pytest.raises(DataError, match="'format'"):
        SynthDataset(tmp_path)


def _slanted_plane_view(W, H, t, n=(0.3, 0.1, 1.0), d=3.0):
    """Camera translated by t (world = camera-0 frame), looking at the plane n.X = d: depth float16."""
    from pointst3r_net.data import View
    K = np.array([W * 0.9, W * 0.9, W / 2, H / 2])
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(uu - K[2]) / K[0], (vv - K[3]) / K[1], np.ones_like(uu)], -1)
    n = np.asarray(n, float)
    z = (d - n @ np.asarray(t, float)) / (rays @ n)  # ray z-component is 1
    w2c = np.eye(4)
    w2c[:3, 3] = -np.asarray(t, float)
    rgb = np.zeros((H, W, 3), np.uint8)
    return View(rgb, z.astype(np.float16).astype(np.float32), np.zeros((H, W), np.uint8), K, w2c,
                np.eye(4)[None])


def test_visibility_uses_correspondence_tolerance(ds, tmp_path):
    """Regression: dense visibility used the 1e-4 `occlusion_tolerance` (meant for the exact
    track test) instead of `correspondence_tolerance`, so on slanted surfaces (float16 depth,
    nearest pixel centre) most visible correspondences were marked occluded: no matches, noise
    visibility targets."""
    # the fixture's dataset.json has no correspondence_tolerance: generator defaults
    assert (ds.rel, ds.abs) == (0.03, 0.01)
    root = write_dataset(tmp_path / "d", n_videos=1, T=2, W=16, H=12)
    meta = json.loads((root / "dataset.json").read_text())
    meta["correspondence_tolerance"] = {"relative": 0.05, "absolute": 0.02}
    (root / "dataset.json").write_text(json.dumps(meta))
    d2 = SynthDataset(root)
    assert (d2.rel, d2.abs) == (0.05, 0.02)
    # a slanted plane seen from two nearby cameras, nothing in front: everything in frame is visible
    vi, vj = _slanted_plane_view(64, 48, (0, 0, 0)), _slanted_plane_view(64, 48, (0.15, 0.05, 0.1))
    c = correspondences(vi, vj, ds.rel, ds.abs)
    assert c["inframe"].sum() > 0.5 * c["valid"].sum()
    assert c["visible"].sum() / c["inframe"].sum() > 0.99
    tight = correspondences(vi, vj, 1e-4, 1e-4)  # the old (wrong) tolerance loses most of them
    assert tight["visible"].sum() / tight["inframe"].sum() < 0.5
