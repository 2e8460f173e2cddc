"""The CPU training levers: same-scale crops (free token grid), matching-only steps, the
dynamic-share curriculum, the packed (memory-mapped) dataset."""
import json
import math

import numpy as np
import pytest
import torch

from pointst3r_net.checkpoint import load_checkpoint
from pointst3r_net.config import get_config
from pointst3r_net.data import DataError, SynthDataset, crop_window, jitter_box, load_pair, pack_dataset, sample_pair
from pointst3r_net.model import build_model
from pointst3r_net.train import dyn_ratio_at, make_batch, parse_crop, step_plan, train
from synth_fixture import write_dataset


# the synthetic dataset fixture and the tiny-config argument builder of test_train.py
from test_train import _args, data  # noqa: E402,F401


def test_configured_grid_is_the_exported_computation():
    """At the configured size the network uses the registered RoPE buffers (the exported
    graphs' constants), and the batched siamese encoding equals two separate passes."""
    torch.manual_seed(0)
    net = build_model(get_config("tiny"), init="random")
    c, s = net.rope("enc", net.cfg.grid)
    assert c is net.rope_cos_enc and s is net.rope_sin_enc
    i1, i2 = torch.randn(2, 3, 48, 64), torch.randn(2, 3, 48, 64)
    net.train()
    with torch.no_grad():
        a = net(i1, i2, pointmap=True)
        f1, f2 = net.encode(i1), net.encode(i2)
        b = net.forward_tokens(f1, f2, pointmap=True)
    for k in b:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)


def test_free_token_grid():
    """Any multiple of the patch runs (RoPE tables for that grid, heads reshaped to it); a
    crop's RoPE table is the configured grid's table restricted to the crop's rows/cols."""
    torch.manual_seed(0)
    net = build_model(get_config("tiny"), init="random").eval()
    with torch.no_grad():
        r = net(torch.randn(1, 3, 32, 48), torch.randn(1, 3, 32, 48), pointmap=True)
    assert r["desc1"].shape == (1, 32, 48, 24) and r["vis2"].shape == (1, 32, 48)
    assert r["pts3d2"].shape == (1, 32, 48, 3) and torch.isfinite(r["pts3d1"]).all()
    torch.testing.assert_close(r["desc1"].norm(dim=-1), torch.ones(1, 32, 48))
    c_full, _ = net.rope("dec", (3, 4))
    c_crop, _ = net.rope("dec", (2, 3))
    idx = torch.tensor([0, 1, 2, 4, 5, 6])  # rows 0-1, cols 0-2 of the 3x4 grid
    torch.testing.assert_close(c_crop, c_full[idx])
    with pytest.raises(ValueError, match="multiple of the patch"):
        net(torch.randn(1, 3, 40, 48), torch.randn(1, 3, 40, 48))
    with pytest.raises(ValueError, match="views differ"):
        net(torch.randn(1, 3, 32, 48), torch.randn(1, 3, 48, 64))


def test_crop_pairs_share_the_window(data):
    """A crop is a window at the model's scale over the same region of both frames; its
    supervision indexes the crop's pixels and agrees with the full-frame supervision."""
    ds = SynthDataset(data)
    rng = np.random.default_rng(3)
    box = crop_window(rng, (0.0, 0.0, 64.0, 48.0), 64, 48, 32, 32)
    assert math.isclose(box[2] - box[0], 32) and math.isclose(box[3] - box[1], 32)
    assert 0 <= box[0] and box[2] <= 64 and 0 <= box[1] and box[3] <= 48
    # a 64x48 crop of a 64x48 frame without augmentation is the full-frame view, bit for bit
    full = load_pair(ds, np.random.default_rng(5), 64, 48, [3], augment=False, vid=ds.videos[0], ij=(2, 5))
    same = load_pair(ds, np.random.default_rng(5), 64, 48, [3], augment=False, vid=ds.videos[0], ij=(2, 5),
                     crop=(64, 48))
    for k in ("img1", "img2", "pts1", "pts2", "vis1", "m1", "m2", "mdyn"):
        np.testing.assert_array_equal(full[k], same[k])
    for seed in range(4):
        tg = load_pair(ds, np.random.default_rng(seed), 64, 48, [1, 3, 6], augment=True, crop=(32, 32))
        assert tg["img1"].shape == (32, 32, 3) and tg["img2"].shape == (32, 32, 3)
        assert tg["pts1"].shape == (32, 32, 3) and tg["vis1"].shape == (32, 32)
        if len(tg["m1"]):
            assert tg["m1"].max() < 32 * 32 and tg["m2"].max() < 32 * 32


def test_shifted_crops(data):
    """--shift / --scale-jitter: view 2's window moves (and scales) against view 1's, stays
    inside the frame, and the supervision follows it: the same frame twice with view 2's
    window moved by d model pixels maps every pixel by exactly d."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        b = jitter_box(rng, (10.0, 8.0, 42.0, 40.0), 64, 48, 32, 32, 12.0, 1.3)
        assert -1e-9 <= b[0] < b[2] <= 64 + 1e-9 and -1e-9 <= b[1] < b[3] <= 48 + 1e-9
        np.testing.assert_allclose((b[2] - b[0]) / (b[3] - b[1]), 1.0)
        assert 32 / 1.3 - 1e-6 <= b[2] - b[0] <= 32 * 1.3 + 1e-6
    # no jitter: the box itself
    assert jitter_box(rng, (10.0, 8.0, 42.0, 40.0), 64, 48, 32, 32, 0.0, 1.0) == (10.0, 8.0, 42.0, 40.0)
    # a box larger than the frame shrinks to fit
    b = jitter_box(rng, (0.0, 0.0, 64.0, 48.0), 64, 48, 64, 48, 0.0, 2.0)
    assert b[2] - b[0] <= 64 + 1e-9 and b[3] - b[1] <= 48 + 1e-9
    ds = SynthDataset(data)
    moved = 0
    for seed in range(6):
        tg = load_pair(ds, np.random.default_rng(seed), 64, 48, [1], augment=False, vid=ds.videos[0], ij=(2, 2),
                       crop=(32, 32), shift=6.0)
        m1xy = np.stack([tg["m1"] % 32, tg["m1"] // 32], 1) + 0.5
        d = tg["m2xy"] - m1xy
        assert len(d) > 100
        # one rigid shift for every pixel, at most 6 model pixels per axis
        np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-3)
        assert np.abs(d[0]).max() <= 6 + 1e-6
        moved += np.abs(d[0]).max() > 0.5
        # and the colours agree at the matches
        c1 = tg["img1"].reshape(-1, 3)[tg["m1"]].astype(float)
        c2 = tg["img2"].reshape(-1, 3)[tg["m2"]].astype(float)
        assert np.median(np.abs(c1 - c2).max(axis=1)) < 30
    assert moved >= 4
    # off by default: the shared window (same randomness as before the option existed)
    a = load_pair(ds, np.random.default_rng(1), 64, 48, [1, 3], augment=True, crop=(32, 32))
    b = load_pair(ds, np.random.default_rng(1), 64, 48, [1, 3], augment=True, crop=(32, 32), shift=0.0)
    np.testing.assert_array_equal(a["m2xy"], b["m2xy"])


def test_stride_weights():
    rng = np.random.default_rng(0)
    uni = np.array([abs(np.subtract(*sample_pair(rng, 48, [1, 20, 40], "uniform"))) for _ in range(3000)])
    lin = np.array([abs(np.subtract(*sample_pair(rng, 48, [1, 20, 40], "linear"))) for _ in range(3000)])
    assert set(uni) == {1, 20, 40} and 0.29 < (uni == 1).mean() < 0.38  # 1/3
    assert (lin == 1).mean() < 0.04  # 1/61
    with pytest.raises(ValueError, match="stride weights"):
        sample_pair(rng, 48, [1, 2, 3], "square")


def test_step_plan_and_curriculum(data):
    a = _args(data, "/nonexistent", "--crop", "32x32", "--crop-steps", "5", "--pointmap-every", "3",
              "--dyn-ratio", "0.95", "--dyn-ratio-start", "0.5", "--dyn-ratio-steps", "4")
    crop = parse_crop(a.crop, get_config("tiny"))
    assert crop == (32, 32)
    plans = [step_plan(s, a, crop) for s in range(7)]
    assert [p[0] for p in plans] == [(32, 32)] * 5 + [None] * 2
    assert [p[1] for p in plans] == [True, False, False, True, False, False, True]
    assert [dyn_ratio_at(s, a) for s in range(6)] == [0.5] * 4 + [0.95] * 2
    b = _args(data, "/nonexistent", "--crop", "32x32", "--crop-steps", "7", "--full-every", "3")
    assert [step_plan(s, b, crop)[0] for s in range(9)] == [(32, 32), (32, 32), None] * 2 + [(32, 32), None, None]
    for bad in ("40x32", "32", "128x96", "0x16"):
        with pytest.raises(SystemExit, match="--crop"):
            parse_crop(bad, get_config("tiny"))


def test_training_with_levers_logs_and_resumes(data, tmp_path):
    """Crops then full size, the DPT heads every 2nd step (the others log no regression), the
    curriculum; --resume continues exactly."""
    extra = ["--crop", "32x32", "--crop-steps", "3", "--pointmap-every", "2", "--dyn-ratio-start", "0.5",
             "--dyn-ratio-steps", "2", "--save-every", "3", "--snapshot-every", "3"]
    full = train(_args(data, tmp_path / "a", "--steps", "6", *extra))
    h = full["history"]
    assert [x["size"] for x in h] == [[32, 32]] * 3 + [[64, 48]] * 3
    assert [x["pointmap"] for x in h] == [True, False] * 3
    assert all(math.isnan(x["conf_regr"]) != x["pointmap"] for x in h)
    assert [x["dyn_ratio"] for x in h] == [0.5, 0.5, 0.95, 0.95, 0.95, 0.95]
    assert all(np.isfinite(x["total"]) for x in h)
    snaps = sorted(p.name for p in (tmp_path / "a").glob("snap_*.pth"))
    assert snaps == ["snap_000003.pth", "snap_000006.pth"]
    ck = torch.load(tmp_path / "a" / "snap_000003.pth", weights_only=True)
    assert ck["pairs"] == 6 and "optimizer" not in ck
    lines = [json.loads(x) for x in (tmp_path / "a" / "losses.jsonl").read_text().splitlines()]
    assert len(lines) == 6 and math.isnan(lines[1]["conf_regr"])
    train(_args(data, tmp_path / "b", "--steps", "3", *extra))
    part = train(_args(data, tmp_path / "b", "--steps", "6", "--resume", *extra))
    np.testing.assert_allclose([x["total"] for x in h], [x["total"] for x in part["history"]], rtol=1e-5)
    assert part["history"][-1]["time"] >= part["history"][2]["time"]


def test_packed_dataset_is_identical(data, tmp_path):
    """The packed copy gives the same frames, annotations and training batches, bit for bit;
    a pack of another dataset or a missing pack is refused with the file named."""
    pk = tmp_path / "packed"
    assert pack_dataset(data, pk, progress=False) == 2
    assert pack_dataset(data, pk, progress=False) == 0  # already packed: kept
    a, b = SynthDataset(data), SynthDataset(data, packed=pk)
    v = a.videos[1]
    np.testing.assert_array_equal(a.frame(v, 7), b.frame(v, 7))
    for k in ("depth", "object_id", "intrinsics", "extrinsics_w2c", "object_poses"):
        np.testing.assert_array_equal(np.asarray(a.annotations(v)[k], np.float64),
                                      np.asarray(b.annotations(v)[k], np.float64))
    cfg = get_config("tiny")
    for crop in (None, (32, 32)):
        ba = make_batch(a, np.random.default_rng([0, 4]), cfg, 2, [1, 3, 6], True, crop=crop)
        bb = make_batch(b, np.random.default_rng([0, 4]), cfg, 2, [1, 3, 6], True, crop=crop)
        for k in ("img1", "img2", "pts1", "pts2", "vis1", "vis2", "valid1"):
            torch.testing.assert_close(ba[k], bb[k], rtol=0, atol=0)
        for x, y in zip(ba["m2"], bb["m2"]):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(DataError, match="pack.json"):
        SynthDataset(data, packed=tmp_path)
    other = write_dataset(tmp_path / "other", n_videos=1, T=6, W=64, H=48)
    with pytest.raises(DataError, match="another dataset"):
        SynthDataset(other, packed=pk)
    with pytest.raises(DataError, match="another dataset"):
        pack_dataset(other, pk, progress=False)


def test_visibility_prior_correction(data, tmp_path):
    """calibrate-vis measures the visible share on training pairs and shifts both views'
    visibility logits by its logit; the rest of the checkpoint is unchanged."""
    from pointst3r_net.calibrate import main as calibrate, visible_share

    train(_args(data, tmp_path / "r", "--steps", "1"))
    out = tmp_path / "cal.pth"
    calibrate(["--checkpoint", str(tmp_path / "r" / "last.pth"), "--data", str(data), "--out", str(out),
               "--pairs", "6"])
    a = torch.load(tmp_path / "r" / "last.pth", weights_only=False)
    b = torch.load(out, weights_only=False)
    pi = visible_share(SynthDataset(data), 64, 48, 6, 99, list(range(1, 12)))
    assert 0 < pi < 1 and math.isclose(b["vis_prior"]["visible_share"], pi)
    shift = math.log(pi / (1 - pi))
    for k, v in a["model"].items():
        if k.endswith("head_vis.fc2.bias"):
            torch.testing.assert_close(b["model"][k], v + shift)
        else:
            assert torch.equal(b["model"][k], v), k
    with pytest.raises(SystemExit, match="exists"):
        calibrate(["--checkpoint", str(out), "--data", str(data), "--out", str(out)])
    with pytest.raises(SystemExit, match="already prior-corrected"):
        calibrate(["--checkpoint", str(out), "--data", str(data), "--out", str(tmp_path / "twice.pth")])


def test_train_only_leaves_the_rest_unchanged(data, tmp_path):
    """--train-only the DPT heads: every other weight stays bit-identical (the 2D outputs of a
    pointmap-only phase are those of the model it started from)."""
    train(_args(data, tmp_path / "base", "--steps", "1"))
    train(_args(data, tmp_path / "dpt", "--steps", "2", "--init", str(tmp_path / "base" / "last.pth"),
                "--train-only", "downstream_head1.dpt,downstream_head2.dpt", "--train-encoder"))
    a = torch.load(tmp_path / "base" / "last.pth", weights_only=False)["model"]
    b = torch.load(tmp_path / "dpt" / "last.pth", weights_only=False)["model"]
    changed = [k for k in a if not torch.equal(a[k], b[k])]
    assert changed and all(".dpt." in k for k in changed), changed
    with pytest.raises(SystemExit, match="matches no parameter"):
        train(_args(data, tmp_path / "none", "--steps", "1", "--train-only", "no_such_module"))


def test_shift_probe_scores_a_known_answer(data):
    """tools/shift_probe.py: a tracker that matches exactly scores 100 % at every shift, one
    that never moves scores 0 % at every non-zero shift (with median error = the shift)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("shift_probe", Path(__file__).parents[1] / "tools" / "shift_probe.py")
    sp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sp)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(sp.shifted(img, 5)[:, 5:], img[:, :-5])
    assert not sp.shifted(img, 5)[:, :5].any()

    class Exact(torch.nn.Module):
        """View 1's descriptors are one-hot per pixel; each view-2 pixel gets the one-hot of the
        view-1 pixel with its colour (noise colours are unique), so matching is exact; `still`
        describes view 2 as view 1 itself (a tracker that never moves)."""

        def __init__(self, still: bool):
            super().__init__()
            self.still = still

        def forward(self, i1, i2, pointmap=False):
            H, W = i1.shape[-2:]
            a = i1[0].permute(1, 2, 0).reshape(H * W, 3)
            b = (i1 if self.still else i2)[0].permute(1, 2, 0).reshape(H * W, 3)
            # exact match via a distance code: descriptor j of view 2 = e_{index of its colour in view 1}
            idx = {tuple(np.round(v.numpy(), 4)): k for k, v in enumerate(a)}
            d1 = torch.eye(H * W)
            d2 = torch.zeros(H * W, H * W)
            for k, v in enumerate(b):
                j = idx.get(tuple(np.round(v.numpy(), 4)))
                if j is not None:
                    d2[k, j] = 1.0
                else:
                    d2[k, 0] = -1.0
            return {"desc1": d1.reshape(1, H, W, H * W), "desc2": d2.reshape(1, H, W, H * W)}

    exact = sp.probe(Exact(False), [img], [0, 3, 8], step=12)
    still = sp.probe(Exact(True), [img], [0, 3, 8], step=12)
    for dx in (0, 3, 8):
        assert exact[dx]["lt1"] == 1.0 and exact[dx]["median"] == 0.0
    assert still[0]["lt1"] == 1.0
    for dx in (3, 8):
        assert still[dx]["lt2"] == 0.0 and still[dx]["median"] == dx


def test_ema_is_the_running_average_and_resumes(data, tmp_path):
    """--ema: ema_<step>.pth holds the d_n-weighted average of every step's weights
    (d_n = min(decay, (1 + n) / (10 + n))), computed here by hand from the per-step snapshots;
    --resume continues the average exactly; a decay outside [0, 1) is refused."""
    decay = 0.6
    run = tmp_path / "a"
    train(_args(data, run, "--steps", "6", "--snapshot-every", "1", "--ema", str(decay)))
    torch.manual_seed(0)  # train's --seed 0 before it builds the network
    init = build_model(get_config("tiny")).state_dict()
    key = "dec_blocks.0.attn.qkv.weight"
    avg = init[key].clone().float()
    for n in range(6):
        w = torch.load(run / f"snap_{n + 1:06d}.pth", weights_only=True)["model"][key]
        d = min(decay, (1 + n) / (10 + n))
        avg = d * avg + (1 - d) * w.float()
    e6 = torch.load(run / "ema_000006.pth", weights_only=True)
    assert e6["step"] == 6 and e6["pairs"] == 12 and "optimizer" not in e6
    torch.testing.assert_close(e6["model"][key], avg, rtol=1e-5, atol=1e-6)
    assert not torch.equal(e6["model"][key], w)
    assert len(list(run.glob("ema_*.pth"))) == 6
    # stopped at step 3 (inside the warm-up, so the schedule does not depend on --steps) and
    # resumed: the same average as the run that was not interrupted
    extra = ["--save-every", "3", "--snapshot-every", "3", "--ema", str(decay)]
    train(_args(data, tmp_path / "b", "--steps", "3", *extra))
    train(_args(data, tmp_path / "b", "--steps", "6", "--resume", *extra))
    torch.testing.assert_close(torch.load(tmp_path / "b" / "ema_000006.pth", weights_only=True)["model"][key],
                               e6["model"][key], rtol=1e-5, atol=1e-7)
    # the average loads as a checkpoint
    assert load_checkpoint(build_model(get_config("tiny")), run / "ema_000006.pth").missing == []
    with pytest.raises(SystemExit, match="--ema"):
        train(_args(data, tmp_path / "c", "--steps", "1", "--ema", "1.0"))
    train(_args(data, tmp_path / "d", "--steps", "1"))
    with pytest.raises(SystemExit, match="no 'ema'"):
        train(_args(data, tmp_path / "d", "--steps", "2", "--resume", "--ema", "0.9"))
