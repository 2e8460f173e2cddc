"""Dense localisation term, teacher maps and similarity distillation (issue 23)."""
import json

import numpy as np
import pytest
import torch

from pointst3r_net.data import DataError, SynthDataset, load_pair
from pointst3r_net.losses import bilinear_targets, dense_localisation_loss, distill_loss, regress_loss
from pointst3r_net.teacher import TEACHERS, TeacherMaps, fit_pca, sample_teacher, write_teacher
from pointst3r_net.train import build_parser, make_batch, train
from synth_fixture import write_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("synth"), n_videos=2, T=12, W=64, H=48)


def test_bilinear_targets_hand_computed():
    W, H = 5, 4
    # (2.5, 1.5) is the centre of pixel (2, 1): all weight there
    idx, w = bilinear_targets(np.array([[2.5, 1.5]], np.float32), W, H)
    assert idx[0, 0] == 1 * W + 2 and abs(w[0, 0] - 1) < 1e-6 and abs(w[0].sum() - 1) < 1e-6
    # (3.0, 1.75): halfway between centres 2.5 and 3.5 in x, a quarter from 1.5 to 2.5 in y
    idx, w = bilinear_targets(np.array([[3.0, 1.75]], np.float32), W, H)
    got = {int(i): float(x) for i, x in zip(idx[0], w[0])}
    want = {1 * W + 2: 0.5 * 0.75, 1 * W + 3: 0.5 * 0.75, 2 * W + 2: 0.5 * 0.25, 2 * W + 3: 0.5 * 0.25}
    assert got.keys() == want.keys() and all(abs(got[k] - want[k]) < 1e-6 for k in want)
    # at the frame's corner the outside centres clamp onto the corner pixel: weights still sum to 1
    idx, w = bilinear_targets(np.array([[0.1, 0.2]], np.float32), W, H)
    assert set(idx[0].tolist()) == {0} and abs(w[0].sum() - 1) < 1e-6


def test_dense_loss_prefers_the_true_pixel_to_its_neighbour():
    torch.manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(20, 8), dim=-1)
    i1 = torch.arange(20)
    tidx = torch.stack([i1] * 4, 1)
    tw = torch.full((20, 4), 0.25)
    right = dense_localisation_loss(d, d, i1, tidx, tw, 0.05).mean()
    off = dense_localisation_loss(d, d, i1, (tidx + 1) % 20, tw, 0.05).mean()
    assert right < 0.05 < off
    # with uniform descriptors every pixel scores the same: the loss is log(HW)
    u = torch.nn.functional.normalize(torch.ones(20, 8), dim=-1)
    assert abs(float(dense_localisation_loss(u, u, i1, tidx, tw, 0.05).mean()) - np.log(20)) < 1e-5


def test_distill_loss_zero_when_student_equals_teacher():
    torch.manual_seed(1)
    t = torch.nn.functional.normalize(torch.randn(30, 16), dim=-1)
    q = torch.arange(10)
    same = distill_loss(t, t, t, t, q, 0.05, 0.05)
    assert float(same.abs().max()) < 1e-5
    # a student whose view 2 is shuffled puts its mass on the wrong pixels
    perm = torch.randperm(30)
    assert float(distill_loss(t, t[perm], t, t, q, 0.05, 0.05).mean()) > 1.0


def test_sample_teacher_identity_and_shift():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 8, 4)).astype(np.float32)
    unit = m / np.linalg.norm(m, axis=-1, keepdims=True)
    # stride 4: the frame is 32x24, a full-frame box at 8x6 output samples the cell centres
    got = sample_teacher(m, 4.0, (0, 0, 32, 24), 8, 6)
    np.testing.assert_allclose(got, unit, atol=1e-5)
    # a box shifted by one cell in x reads the next column
    got = sample_teacher(m, 4.0, (4, 0, 24, 24), 5, 6)
    np.testing.assert_allclose(got, unit[:, 1:6], atol=1e-5)
    # halfway between two cell centres: the normalised mean of the two
    got = sample_teacher(m, 4.0, (2, 0, 6, 4), 1, 1)
    mid = (m[0, 0] + m[0, 1]) / 2
    np.testing.assert_allclose(got[0, 0], mid / np.linalg.norm(mid), atol=1e-5)


def test_fit_pca_recovers_a_plane():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(10, 2)))[0]
    x = rng.normal(size=(500, 2)) @ basis.T * np.array([3.0, 1.0]).mean() + 5
    mean, b, share = fit_pca(x.astype(np.float32), 2)
    assert share > 0.999
    # the two principal directions span the plane
    np.testing.assert_allclose(np.abs(np.linalg.svd(b.T @ basis)[1]), 1, atol=1e-4)


class _ConvTeacher:
    """A real (random-weight) conv net with the teacher interface, so the folder writer, reader
    and training path run where the pretrained wheels were not fetched."""

    name = "conv"

    def __init__(self, weights_dir, scale):
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Conv2d(3, 16, 3, padding=1), torch.nn.ReLU(),
                                       torch.nn.Conv2d(16, 12, 3, stride=2, padding=1))
        self.weights = weights_dir / "conv.pt"
        torch.save(self.net.state_dict(), self.weights)
        self.scale, self.stride = scale, 2.0 / scale

    @torch.inference_mode()
    def __call__(self, rgb):
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 255
        return torch.nn.functional.normalize(self.net(x), dim=1).permute(0, 2, 3, 1).numpy()


@pytest.fixture()
def conv_teacher(monkeypatch):
    monkeypatch.setitem(TEACHERS, "conv", _ConvTeacher)


def test_teacher_folder_roundtrip_and_training(data, tmp_path, conv_teacher):
    out = tmp_path / "teach"
    meta = write_teacher(data, None, tmp_path, "conv", 1.0, 6, out, batch=4, pca_frames=8, progress=False)
    assert meta["videos_written"] == 2 and meta["channels"] == 6
    ds = SynthDataset(data)
    tm = TeacherMaps(out, ds)
    v = tm.video(ds.videos[0])
    assert v.shape == (12, 24, 32, 6) and v.dtype == np.float16
    # the stored map is the teacher's output projected on the PCA basis
    info = json.loads((out / "teach.json").read_text())
    f = _ConvTeacher(tmp_path, 1.0)(ds.frame(ds.videos[0], 3)[None])[0]
    proj = (f - np.asarray(info["pca_mean"], np.float32)) @ np.asarray(info["pca_basis"], np.float32)
    np.testing.assert_allclose(v[3].astype(np.float32), proj, atol=2e-2)
    # a re-run writes nothing new; another setting in the same folder is refused
    assert write_teacher(data, None, tmp_path, "conv", 1.0, 6, out, progress=False)["videos_written"] == 0
    with pytest.raises(DataError, match="another dataset or teacher setting"):
        write_teacher(data, None, tmp_path, "conv", 1.0, 4, out, progress=False)
    # a training pair carries both views' teacher maps at the view's size
    tg = load_pair(ds, np.random.default_rng(0), 64, 48, [2, 4], teacher=tm)
    assert tg["teach1"].shape == (48, 64, 6) and tg["teach2"].shape == (48, 64, 6)
    # distillation + dense term train and log
    args = build_parser().parse_args(["--data", str(data), "--out", str(tmp_path / "run"), "--config", "tiny",
                                      "--batch", "2", "--npos", "128", "--threads", "1", "--warmup", "1",
                                      "--steps", "3", "--log-every", "1000", "--teacher", str(out),
                                      "--w-distill", "0.5", "--w-dense", "0.1", "--dense-queries", "64"])
    h = train(args)["history"]
    assert all(np.isfinite(x["distill"]) and x["distill"] > 0 for x in h)
    assert all(np.isfinite(x["dense_static"]) for x in h)


def test_teacher_folder_for_another_dataset_refused(data, tmp_path, conv_teacher):
    out = tmp_path / "teach"
    write_teacher(data, None, tmp_path, "conv", 1.0, 4, out, batch=4, pca_frames=4, max_videos=1, progress=False)
    other = write_dataset(tmp_path / "other", n_videos=1, T=6, W=64, H=48)
    with pytest.raises(DataError, match="another dataset"):
        TeacherMaps(out, SynthDataset(other))
    with pytest.raises(DataError, match="teach.json: missing"):
        TeacherMaps(tmp_path / "nothing", SynthDataset(data))


def test_distill_flags_checked(data, tmp_path):
    base = ["--data", str(data), "--out", str(tmp_path / "r"), "--config", "tiny", "--steps", "1"]
    with pytest.raises(SystemExit, match="need --teacher"):
        train(build_parser().parse_args(base + ["--w-distill", "1"]))


def test_dense_overfit_localises(data, tmp_path):
    """On one fixed pair the dense term alone brings nearest-descriptor matches within 1.5 px."""
    from test_train import _match_accuracy
    from pointst3r_net.checkpoint import load_checkpoint
    from pointst3r_net.config import get_config
    from pointst3r_net.model import build_model
    from pointst3r_net.train import make_batch

    args = build_parser().parse_args(["--data", str(data), "--out", str(tmp_path / "d"), "--config", "tiny",
                                      "--batch", "1", "--npos", "1024", "--threads", "1", "--warmup", "5",
                                      "--lr", "2e-3", "--steps", "120", "--overfit", "--log-every", "1000",
                                      "--w-static", "0", "--w-dynamic", "0", "--w-vis", "0", "--pointmap-every", "0",
                                      "--w-dense", "1", "--dense-queries", "512"])
    h = train(args)["history"]
    cfg = get_config("tiny")
    batch = make_batch(SynthDataset(data), np.random.default_rng([0, 0]), cfg, 1,
                       [10, 30, 50, 70, 90, 110, 130, 150, 170], augment=False)
    net = build_model(cfg)
    load_checkpoint(net, tmp_path / "d" / "last.pth")
    acc = _match_accuracy(net, batch, 1.5)
    first = h[0]["dense_static"] + h[0]["dense_dynamic"]
    last = np.mean([x["dense_static"] + x["dense_dynamic"] for x in h[-5:]])
    assert last < 0.6 * first, (first, last)
    assert acc > 0.2, acc


def test_regress_loss_hand_computed():
    t = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    # same direction (any length): 0; opposite: 2; orthogonal: 1
    assert float(regress_loss(3 * t, t)) == pytest.approx(0.0, abs=1e-6)
    assert float(regress_loss(-t, t)) == pytest.approx(2.0, abs=1e-6)
    d = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.8, -0.6]])
    assert float(regress_loss(d, t)) == pytest.approx(1.0, abs=1e-6)
    # the learned map is applied first: a swap of the two channels makes d match t exactly
    swap = torch.nn.Linear(2, 2, bias=False)
    with torch.no_grad():
        swap.weight.copy_(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    assert float(regress_loss(d[:2], t[:2], swap)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError, match="3 channels"):
        regress_loss(torch.ones(4, 3), torch.ones(4, 2))


def test_teacher_share_draws_from_the_right_videos(data, tmp_path, conv_teacher):
    out = tmp_path / "teach"
    write_teacher(data, None, tmp_path, "conv", 1.0, 4, out, batch=4, pca_frames=4, max_videos=1, progress=False)
    ds = SynthDataset(data)
    tm = TeacherMaps(out, ds)
    with_maps = tm.videos_with_maps(ds.videos)
    assert with_maps == ds.videos[:1]
    without = ds.videos[1:]
    cfg = __import__("pointst3r_net.config", fromlist=["get_config"]).get_config("tiny")
    for share, want in ((1.0, set(with_maps)), (0.0, set(without))):
        got = set()
        for k in range(6):
            b = make_batch(ds, np.random.default_rng(k), cfg, 2, [2, 4], augment=False, teacher=tm,
                           pools=(share, with_maps, without))
            got |= {m[0] for m in b["meta"]}
            assert all((x is not None) == (m[0] in with_maps) for x, m in zip(b["teach1"], b["meta"]))
        assert got == want


def test_regression_trains_resumes_and_is_not_exported(data, tmp_path, conv_teacher):
    """--w-regress with the learned map: the term is logged (NaN on steps without teacher pairs
    is allowed, here every pair has maps), the map is saved in last.pth and restored by
    --resume exactly; a control run with --teacher-share alone draws the same pairs."""
    from pointst3r_net.export import export_bundle
    from pointst3r_net.checkpoint import load_checkpoint
    from pointst3r_net.model import build_model
    from pointst3r_net.config import get_config

    teach = tmp_path / "teach"
    write_teacher(data, None, tmp_path, "conv", 1.0, 6, teach, batch=4, pca_frames=8, progress=False)

    def args(out, *extra):
        return build_parser().parse_args(["--data", str(data), "--out", str(out), "--config", "tiny",
                                          "--batch", "2", "--npos", "128", "--threads", "1", "--warmup", "1",
                                          "--log-every", "1000", "--save-every", "2", "--teacher", str(teach),
                                          "--teacher-share", "1", *extra])

    full = train(args(tmp_path / "a", "--steps", "4", "--w-regress", "2"))["history"]
    assert all(0 < x["regress"] < 2 for x in full)
    ck = torch.load(tmp_path / "a" / "last.pth", weights_only=True)
    assert ck["regress_proj"]["weight"].shape == (6, get_config("tiny").local_feat_dim)
    train(args(tmp_path / "b", "--steps", "2", "--w-regress", "2"))
    part = train(args(tmp_path / "b", "--steps", "4", "--w-regress", "2", "--resume"))["history"]
    np.testing.assert_allclose([x["total"] for x in full], [x["total"] for x in part], rtol=1e-5)
    # the control run: same pairs, no regression term
    ctrl = train(args(tmp_path / "c", "--steps", "2"))["history"]
    assert "regress" not in ctrl[0]
    # the exported bundle is the network alone
    net = build_model(get_config("tiny"))
    load_checkpoint(net, tmp_path / "a" / "last.pth")
    export_bundle(net, tmp_path / "bundle")
    assert not any("regress" in p.name for p in (tmp_path / "bundle").iterdir())


def test_regress_flags_checked(data, tmp_path, conv_teacher):
    base = ["--data", str(data), "--out", str(tmp_path / "r"), "--config", "tiny", "--steps", "1"]
    with pytest.raises(SystemExit, match="need --teacher"):
        train(build_parser().parse_args(base + ["--w-regress", "1"]))
    with pytest.raises(SystemExit, match="need --teacher"):
        train(build_parser().parse_args(base + ["--teacher-share", "0.5"]))
    teach = tmp_path / "teach"
    write_teacher(data, None, tmp_path, "conv", 1.0, 6, teach, batch=4, pca_frames=8, progress=False)
    t = ["--teacher", str(teach)]
    with pytest.raises(SystemExit, match="nothing would use it"):
        train(build_parser().parse_args(base + t))
    with pytest.raises(SystemExit, match="--teacher-share 1.5"):
        train(build_parser().parse_args(base + t + ["--teacher-share", "1.5"]))
    with pytest.raises(SystemExit, match="regress-proj none needs"):
        train(build_parser().parse_args(base + t + ["--w-regress", "1", "--regress-proj", "none"]))
