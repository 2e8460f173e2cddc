"""Photograph-on-a-plane training pairs (pointst3r_net/planes.py)."""
import numpy as np
import pytest
from PIL import Image

from pointst3r_net.data import DataError
from pointst3r_net.planes import PhotoPlanes, rotation


def _photo(path, W=320, H=240, seed=0):
    # smooth random colours (bilinear upsampling of a coarse grid): colour is then a continuous
    # function of position and a bilinear lookup at the exact match must reproduce it
    g = np.random.default_rng(seed).integers(0, 256, (H // 16, W // 16, 3)).astype(np.uint8)
    Image.fromarray(g).resize((W, H), Image.Resampling.BILINEAR).save(path)


@pytest.fixture
def photos(tmp_path):
    for i in range(2):
        _photo(tmp_path / f"p{i}.png", seed=i)
    return PhotoPlanes(tmp_path)


def _bilinear(img, xy):
    """img [H,W,3] at raster-convention points xy [N,2] (pixel (x, y) covers [x, x+1))."""
    H, W = img.shape[:2]
    x = np.clip(xy[:, 0] - 0.5, 0, W - 1.001)
    y = np.clip(xy[:, 1] - 0.5, 0, H - 1.001)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = img.astype(np.float64)
    return ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x0 + 1] + (1 - fx) * fy * im[y0 + 1, x0]
            + fx * fy * im[y0 + 1, x0 + 1])


def test_rotation_is_orthonormal():
    R = rotation(0.3, -0.2, 0.5)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize("crop", [None, (128, 96)])
def test_matches_land_on_the_same_colour(photos, crop):
    """The exact sub-pixel match of every visible pixel of view 1 has view 1's colour in view 2
    (no photometric augmentation), for small and large motions alike."""
    rng = np.random.default_rng(3)
    for _ in range(6):
        tg = photos.load_pair(rng, 256, 192, crop=crop, augment=False)
        h, w = tg["img1"].shape[:2]
        assert (w, h) == (crop or (256, 192))
        assert len(tg["m1"]) > 0.3 * w * h
        assert not tg["mdyn"].any()
        c1 = tg["img1"].reshape(-1, 3)[tg["m1"]].astype(np.float64)
        xy = tg["m2xy"]
        inner = (xy[:, 0] > 1) & (xy[:, 0] < w - 1) & (xy[:, 1] > 1) & (xy[:, 1] < h - 1)
        c2 = _bilinear(tg["img2"], xy[inner])
        err = np.abs(c1[inner] - c2).mean(axis=1)
        assert np.median(err) < 3.0, np.median(err)
        # m2 is the pixel that contains the exact match (m2xy is its float32 copy: 1e-3 px slack)
        px, py = tg["m2"] % w, tg["m2"] // w
        assert np.all((xy[:, 0] >= px - 1e-3) & (xy[:, 0] <= px + 1 + 1e-3) & (xy[:, 1] >= py - 1e-3)
                      & (xy[:, 1] <= py + 1 + 1e-3))
        assert tg["meta"][0].startswith("photo:")


@pytest.mark.parametrize("crop", [None, (128, 96)])
def test_still_pairs_are_the_identity(tmp_path, crop):
    """With still=1 camera 2 is camera 1: the same image twice (without colour jitter), every
    pixel matched to its own centre; still=0 draws exactly the pairs of a PhotoPlanes without
    the option (older commands reproduce)."""
    for i in range(2):
        _photo(tmp_path / f"p{i}.png", seed=i)
    still = PhotoPlanes(tmp_path, still=1.0)
    rng = np.random.default_rng(7)
    for _ in range(3):
        tg = still.load_pair(rng, 256, 192, crop=crop, augment=False)
        h, w = tg["img1"].shape[:2]
        np.testing.assert_array_equal(tg["img1"], tg["img2"])
        np.testing.assert_array_equal(tg["m1"], tg["m2"])
        centres = np.stack([tg["m1"] % w, tg["m1"] // w], axis=1) + 0.5
        np.testing.assert_allclose(tg["m2xy"], centres, atol=1e-3)
        assert len(tg["m1"]) > 0.3 * w * h
    jittered = still.load_pair(np.random.default_rng(8), 256, 192, crop=crop)
    assert not np.array_equal(jittered["img1"], jittered["img2"])
    a = PhotoPlanes(tmp_path).load_pair(np.random.default_rng(9), 256, 192, crop=crop)
    b = PhotoPlanes(tmp_path, still=0.0).load_pair(np.random.default_rng(9), 256, 192, crop=crop)
    np.testing.assert_array_equal(a["img2"], b["img2"])
    np.testing.assert_array_equal(a["m2xy"], b["m2xy"])
    with pytest.raises(DataError, match="--photo-still"):
        PhotoPlanes(tmp_path, still=1.5)


def test_pointmaps_lie_on_one_plane(photos):
    """Both views' points (in camera 1) lie on a single plane: the photo's."""
    tg = photos.load_pair(np.random.default_rng(5), 256, 192, augment=False)
    P = np.concatenate([tg["pts1"][tg["valid1"]], tg["pts2"][tg["valid2"]]]).astype(np.float64)
    c = P.mean(0)
    s = np.linalg.svd(P - c, compute_uv=False)
    assert s[2] / s[0] < 1e-4, s


def test_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="not a folder"):
        PhotoPlanes(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DataError, match="no .png"):
        PhotoPlanes(tmp_path)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    p = PhotoPlanes(tmp_path)
    with pytest.raises(DataError, match="bad.png"):
        p.load_pair(np.random.default_rng(0), 256, 192)
    (tmp_path / "bad.png").unlink()
    Image.new("RGB", (100, 60)).save(tmp_path / "tiny.png")
    with pytest.raises(DataError, match="tiny.png.*smaller than"):
        PhotoPlanes(tmp_path).load_pair(np.random.default_rng(0), 256, 192)


def test_photo_teacher_roundtrip_and_training(photos, tmp_path, monkeypatch):
    """The photo teacher folder (a real random-weight conv net standing in for DISK): maps at
    the photo's scale, PCA'd; each plane pair carries both views' warped maps, equal at the
    matches (the same photo point); a run with --w-regress on photo pairs trains and logs."""
    from test_distill import _ConvTeacher
    from test_train import _args
    from synth_fixture import write_dataset
    from pointst3r_net.teacher import TEACHERS, write_photo_teacher
    from pointst3r_net.train import train

    monkeypatch.setitem(TEACHERS, "conv", _ConvTeacher)
    out = tmp_path / "pt"
    meta = write_photo_teacher(photos.root, tmp_path, "conv", width=200, channels=6, out=out, progress=False)
    assert meta["photos_written"] == 2 and meta["photos"] == ["p0.png", "p1.png"]
    m = np.load(out / "p0.png.npy")
    assert m.dtype == np.float16 and m.shape == (75, 100, 6)  # 200 x 150, the conv's stride 2
    assert write_photo_teacher(photos.root, tmp_path, "conv", 200, 6, out, progress=False)["photos_written"] == 0
    with pytest.raises(DataError, match="another teacher setting"):
        write_photo_teacher(photos.root, tmp_path, "conv", 200, 4, out, progress=False)
    pt = PhotoPlanes(photos.root, teacher=out)
    tg = pt.load_pair(np.random.default_rng(1), 256, 192, augment=False)
    t1, t2 = tg["teach1"].reshape(-1, 6), tg["teach2"]
    assert tg["teach2"].shape == (192, 256, 6)
    np.testing.assert_allclose(np.linalg.norm(t1[tg["m1"]], axis=1), 1, atol=1e-4)
    # at each match, view 2's map (bilinear at the exact match) is view 1's
    w = 256
    xy = tg["m2xy"]
    inner = (xy[:, 0] > 1) & (xy[:, 0] < w - 1) & (xy[:, 1] > 1) & (xy[:, 1] < 191)
    cos = (t1[tg["m1"]][inner] * _bilinear(t2, xy[inner])).sum(1)
    assert np.median(cos) > 0.98, np.median(cos)
    # a folder for other photos is refused, naming the missing one
    (photos.root / "p2.png").write_bytes((photos.root / "p0.png").read_bytes())
    with pytest.raises(DataError, match="lacks p2.png"):
        PhotoPlanes(photos.root, teacher=out)
    (photos.root / "p2.png").unlink()
    with pytest.raises(DataError, match="photo_teach.json: missing"):
        PhotoPlanes(photos.root, teacher=tmp_path / "none")
    # training: every pair a photo pair with its teacher maps, the regression logged
    data = write_dataset(tmp_path / "synth", n_videos=1, T=6, W=64, H=48)
    h = train(_args(data, tmp_path / "run", "--steps", "3", "--photos", str(photos.root), "--photo-share", "1",
                    "--photo-teacher", str(out), "--w-regress", "1", "--w-dense", "0.1",
                    "--dense-queries", "32"))["history"]
    assert all(0 < x["regress"] < 2 and x["n_static"] > 0 for x in h)
    with pytest.raises(SystemExit, match="need --photos"):
        train(_args(data, tmp_path / "r2", "--steps", "1", "--photo-share", "0.5"))
    with pytest.raises(SystemExit, match="need --photos"):
        train(_args(data, tmp_path / "r5", "--steps", "1", "--photo-still", "0.5"))
    with pytest.raises(SystemExit, match="--photo-still 2"):
        train(_args(data, tmp_path / "r6", "--steps", "1", "--photos", str(photos.root), "--photo-share", "1",
                    "--photo-still", "2"))
    # still photo pairs train too (every pair one: every match the identity)
    h = train(_args(data, tmp_path / "r7", "--steps", "2", "--photos", str(photos.root), "--photo-share", "1",
                    "--photo-still", "1"))["history"]
    assert all(x["n_static"] > 0 for x in h)
    with pytest.raises(SystemExit, match="nothing would use it"):
        train(_args(data, tmp_path / "r4", "--steps", "1", "--photos", str(photos.root), "--photo-share", "1",
                    "--photo-teacher", str(out)))
    with pytest.raises(SystemExit, match="--photo-share 0"):
        train(_args(data, tmp_path / "r3", "--steps", "1", "--photos", str(photos.root)))


def test_photo_probe_scores_a_known_answer(photos, tmp_path):
    """tools/photo_probe.py: the pairs' truth is view 1's exact match (m2xy) in pixel-index
    coordinates, and a describer that matches every grid point to its true pixel scores
    100 % within 1 px, one that never moves scores the motion."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("photo_probe", Path(__file__).parents[1] / "tools" / "photo_probe.py")
    pp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pp)
    pairs = pp.make_pairs(photos, 256, 192, n=3, seed=0, step=16)
    for img1, img2, q, truth in pairs:
        assert img1.shape == (192, 256, 3) and len(q) > 50
        assert np.all(q % 16 == 8)
    # an oracle: view 1's grid pixels get one-hot descriptors, placed in view 2 at the pixel
    # that holds each one's true match
    it = iter(pairs)

    def oracle(img1, img2):
        _, _, q, truth = next(it)
        d1 = np.zeros((192, 256, len(q)), np.float32)
        d2 = np.zeros_like(d1)
        t = np.clip(np.round(truth).astype(int), 0, [255, 191])
        for i, ((x, y), (tx, ty)) in enumerate(zip(q.astype(int), t)):
            d1[y, x, i] = 1
            d2[ty, tx, i] = 1
        return d1, d2

    r = pp.probe(oracle, pairs)
    assert r["lt1"] == 1.0 and r["points"] == sum(len(p[2]) for p in pairs)
    it = iter(pairs)

    def still(img1, img2):
        d1, _ = oracle(img1, img2)
        return d1, d1

    s = pp.probe(still, pairs)
    motion = np.concatenate([np.linalg.norm(t - q, axis=1) for _, _, q, t in pairs])
    assert np.isclose(s["median"], np.median(motion), atol=1e-4)
