import json

import numpy as np
import pytest
import torch

from pointst3r_net.checkpoint import load_checkpoint
from pointst3r_net.config import get_config
from pointst3r_net.losses import LossConfig, balanced_bce, conf_regression_loss, infonce_pair
from pointst3r_net.model import build_model
from pointst3r_net.train import build_parser, train
from synth_fixture import write_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("synth"), n_videos=2, T=12, W=64, H=48)


def _args(data, out, *extra):
    return build_parser().parse_args(["--data", str(data), "--out", str(out), "--config", "tiny", "--batch", "2",
                                      "--npos", "128", "--threads", "1", "--warmup", "3", "--lr", "1e-3",
                                      "--log-every", "1000", *extra])


def test_overfit_batch_loss_decreases(data, tmp_path):
    res = train(_args(data, tmp_path / "run", "--steps", "25", "--overfit"))
    tot = [h["total"] for h in res["history"]]
    assert all(np.isfinite(tot))
    assert np.mean(tot[-5:]) < 0.6 * np.mean(tot[:3]), tot
    assert res["history"][0]["n_dynamic"] > 0 and res["history"][0]["n_static"] > 0
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000
    # the checkpoint loads by key name into a fresh model
    net = build_model(get_config("tiny"))
    rep = load_checkpoint(net, tmp_path / "run" / "last.pth")
    assert rep.missing == [] and rep.vis_loaded


def test_resume_is_exact(data, tmp_path):
    full = train(_args(data, tmp_path / "a", "--steps", "6", "--save-every", "3"))
    train(_args(data, tmp_path / "b", "--steps", "3", "--save-every", "3"))
    part = train(_args(data, tmp_path / "b", "--steps", "6", "--save-every", "3", "--resume"))
    a = [h["total"] for h in full["history"]]
    b = [h["total"] for h in part["history"]]
    np.testing.assert_allclose(a, b, rtol=1e-5)
    with pytest.raises(SystemExit, match="exists"):
        train(_args(data, tmp_path / "a", "--steps", "6"))


def test_frozen_encoder_with_init(data, tmp_path):
    net = build_model(get_config("tiny"))
    torch.save({"model": net.state_dict()}, tmp_path / "init.pth")
    train(_args(data, tmp_path / "r", "--steps", "2", "--init", str(tmp_path / "init.pth")))
    ck = torch.load(tmp_path / "r" / "last.pth", weights_only=True)
    assert torch.equal(ck["model"]["enc_blocks.0.attn.qkv.weight"], net.state_dict()["enc_blocks.0.attn.qkv.weight"])
    assert not torch.equal(ck["model"]["dec_blocks.0.attn.qkv.weight"], net.state_dict()["dec_blocks.0.attn.qkv.weight"])


def test_loss_pieces():
    # regression is scale invariant: a prediction equal to GT up to scale has zero distance
    g = torch.rand(1, 4, 5, 3) + 0.5
    valid = torch.ones(1, 4, 5, dtype=torch.bool)
    pred = {"pts3d1": 3 * g, "pts3d2": 3 * g, "conf1": torch.ones(1, 4, 5) * 2, "conf2": torch.ones(1, 4, 5) * 2}
    gt = {"pts1": g, "pts2": g, "valid1": valid, "valid2": valid}
    loss, parts = conf_regression_loss(pred, gt, 0.2)
    assert parts["regr1"] < 1e-6 and abs(float(loss) - 2 * (-0.2 * np.log(2))) < 1e-5
    # InfoNCE: perfect descriptors give lower loss than shuffled ones
    d = torch.nn.functional.normalize(torch.randn(50, 24), dim=-1)
    idx = torch.arange(50)
    c = torch.ones(50)
    empty = torch.zeros(0, dtype=torch.long)
    good = infonce_pair(d, d, c, c, idx, idx, empty, empty, 0.05, False, 10.0).mean()
    bad = infonce_pair(d, d, c, c, idx, idx.flip(0), empty, empty, 0.05, False, 10.0).mean()
    assert good < 0.1 < bad
    # balanced BCE weighs the rare class as much as the common one
    logits = torch.zeros(1, 10)
    tgt = torch.zeros(1, 10, dtype=torch.bool)
    tgt[0, 0] = True
    assert abs(float(balanced_bce(logits, tgt, torch.ones_like(tgt))) - np.log(2)) < 1e-6


def test_evaluate_runs(data):
    from pointst3r_net.data import SynthDataset
    from pointst3r_net.evaluate import evaluate

    torch.manual_seed(0)
    res = evaluate(build_model(get_config("tiny")), SynthDataset(data), pairs=2, points=32)
    assert 0 <= res["all"] <= 100 and res["n_static"] + res["n_dynamic"] > 0
    assert res["vis_acc"] is not None


def _match_accuracy(net, batch, px=1.5):
    """Fraction of supervised matches of view 1 whose nearest view-2 descriptor is within px."""
    net.eval()
    with torch.no_grad():
        p = net(batch["img1"], batch["img2"], pointmap=False)
    net.train()
    W = net.cfg.width
    hits = []
    for b in range(len(batch["m1"])):
        d1 = p["desc1"][b].reshape(-1, p["desc1"].shape[-1])
        d2 = p["desc2"][b].reshape(-1, p["desc2"].shape[-1])
        m1, m2 = torch.as_tensor(batch["m1"][b]), torch.as_tensor(batch["m2"][b])
        am = (d1[m1] @ d2.T).argmax(1)
        hits.append((torch.hypot((am % W - m2 % W).float(), (am // W - m2 // W).float()) <= px).float())
    return float(torch.cat(hits).mean())


def test_overfit_one_pair_learns_matching_and_visibility(data, tmp_path):
    """Pipeline sanity (correspondence index order, view order, desc normalisation, conf
    weighting): on one fixed pair the tiny model's nearest-descriptor matches become right and the
    visibility BCE falls well below chance (2 ln 2). A random model matches ~0 % (chance ~0.3 %)."""
    from pointst3r_net.data import SynthDataset
    from pointst3r_net.train import make_batch

    res = train(_args(data, tmp_path / "one", "--steps", "120", "--overfit", "--batch", "1", "--npos", "1024",
                      "--lr", "2e-3", "--warmup", "5"))
    cfg = get_config("tiny")
    ds = SynthDataset(data)
    batch = make_batch(ds, np.random.default_rng([0, 0]), cfg, 1, [10, 30, 50, 70, 90, 110, 130, 150, 170],
                       augment=False)
    net0 = build_model(cfg)
    net = build_model(cfg)
    load_checkpoint(net, tmp_path / "one" / "last.pth")
    acc0, acc = _match_accuracy(net0, batch, 4.0), _match_accuracy(net, batch, 4.0)
    acc1 = _match_accuracy(net, batch, 1.5)
    h = res["history"]
    # chance within 4 px is ~5 %, within 1.5 px ~0.3 % (smooth fixture textures: 1.5 px is hard)
    assert acc0 < 0.1 and acc > 0.3 and acc1 > 0.2, (acc0, acc, acc1)
    assert np.mean([x["vis"] for x in h[-5:]]) < 0.7 * 2 * np.log(2), [x["vis"] for x in h]
    assert np.mean([x["match_static"] + x["match_dynamic"] for x in h[-5:]]) < 0.5 * (h[0]["match_static"] + h[0]["match_dynamic"])


def test_device_option(data, tmp_path):
    """--device auto trains on what the machine has (the CPU here, the GPU where one is);
    a CUDA device on a machine without one is refused up front."""
    res = train(_args(data, tmp_path / "auto", "--steps", "2", "--device", "auto"))
    assert len(res["history"]) == 2 and all(np.isfinite(h["total"]) for h in res["history"])
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="CUDA is not available"):
            train(_args(data, tmp_path / "cuda", "--steps", "1", "--device", "cuda"))
