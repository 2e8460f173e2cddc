from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pointst3r_net.config import get_config
from pointst3r_net.golden import write_golden
from pointst3r_net.model import build_model
from pointst3r_net.tracker import sample_bilinear, track_pair, track_video

GOLDEN = Path(__file__).resolve().parent.parent / "golden"


def _grid_sample_ref(fmap, pts):
    """torch grid_sample with align_corners=True + border padding == integer-centre, clamped bilinear."""
    H, W, C = fmap.shape
    g = torch.from_numpy(pts).clone()
    g[:, 0] = g[:, 0] / (W - 1) * 2 - 1
    g[:, 1] = g[:, 1] / (H - 1) * 2 - 1
    out = F.grid_sample(torch.from_numpy(fmap).permute(2, 0, 1)[None], g[None, None], mode="bilinear",
                        padding_mode="border", align_corners=True)
    return out[0, :, 0].T.numpy()


def test_bilinear_matches_grid_sample():
    rng = np.random.default_rng(0)
    fmap = rng.standard_normal((7, 9, 5)).astype(np.float32)
    pts = np.concatenate([rng.uniform(-2, 11, (50, 2)), [[8, 6], [0, 0], [8.0, 3.5], [4.5, 6.0]]]).astype(np.float32)
    np.testing.assert_allclose(sample_bilinear(fmap, pts), _grid_sample_ref(fmap, pts), atol=1e-5)
    # integer points hit pixels exactly
    assert np.array_equal(sample_bilinear(fmap, np.array([[3, 2]], np.float32))[0], fmap[2, 3])


def test_track_pair_brute_force():
    rng = np.random.default_rng(1)
    H, W, D = 10, 13, 24
    dq = rng.standard_normal((H, W, D)).astype(np.float32)
    dt = rng.standard_normal((H, W, D)).astype(np.float32)
    dt /= np.linalg.norm(dt, axis=-1, keepdims=True)
    pts = rng.uniform(-1, 14, (20, 2)).astype(np.float32)
    vis = rng.standard_normal((H, W)).astype(np.float32)
    r = track_pair(dq, dt, pts, vis)
    q = torch.from_numpy(_grid_sample_ref(dq, pts))
    sim = F.cosine_similarity(q[:, None, :], torch.from_numpy(dt).reshape(1, -1, D), dim=-1)
    idx = sim.argmax(dim=1).numpy()
    assert np.array_equal(r["xy"][:, 0], idx % W) and np.array_equal(r["xy"][:, 1], idx // W)
    qp = np.floor(np.stack([np.clip(pts[:, 0], 0, W - 1), np.clip(pts[:, 1], 0, H - 1)], 1)).astype(int)
    assert np.array_equal(r["visible"], 1 / (1 + np.exp(-vis[qp[:, 1], qp[:, 0]])) > 0.5)


def test_identical_frames_track_themselves():
    """Same frame as query and target: integer query points land on themselves (desc maps equal
    only if the two decoder stacks were equal, so build a model whose view-2 weights copy view 1's)."""
    cfg = get_config("tiny")
    torch.manual_seed(0)
    net = build_model(cfg, init="random").eval()
    net.dec_blocks2.load_state_dict(net.dec_blocks.state_dict())
    net.downstream_head2.load_state_dict(net.downstream_head1.state_dict())
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.uniform(-1, 1, (2, 3, cfg.height, cfg.width)).astype(np.float32))
    img[1] = img[0]
    q = np.array([[0, 5, 7], [0, 30, 20], [0, 63, 47]], np.float32)
    res = track_video(net, img, q)
    np.testing.assert_array_equal(res["tracks"][:, 1], q[:, 1:])
    np.testing.assert_allclose(res["tracks_3d"][:, 0], res["tracks_3d"][:, 1], atol=1e-6)


def test_golden_files_are_current(tmp_path):
    """Regenerating the golden files reproduces the committed ones."""
    write_golden(tmp_path)
    for name in ("tiny_pair.npz", "tracker_cases.npz", "tiny_video.npz"):
        new, old = np.load(tmp_path / name), np.load(GOLDEN / name)
        assert sorted(new.files) == sorted(old.files), name
        for k in new.files:
            if new[k].dtype.kind == "f":
                np.testing.assert_allclose(new[k], old[k], atol=1e-5, rtol=1e-5, err_msg=f"{name}:{k}")
            else:
                np.testing.assert_array_equal(new[k], old[k], err_msg=f"{name}:{k}")
    assert (GOLDEN / "tiny" / "model.json").exists()


def test_golden_bundle_matches_pair_with_onnxruntime():
    from pointst3r_net.parity import ort_session
    import json

    meta = json.loads((GOLDEN / "tiny" / "model.json").read_text())
    z = np.load(GOLDEN / "tiny_pair.npz")
    enc = ort_session(GOLDEN / "tiny" / "encoder.onnx")
    t1 = enc.run(None, {"image": z["image1"]})[0]
    np.testing.assert_allclose(t1, z["tokens1"], atol=1e-4)
    dec = ort_session(GOLDEN / "tiny" / "decoder.onnx")
    outs = dec.run(None, {"tokens1": z["tokens1"], "tokens2": z["tokens2"]})
    for o, v in zip(meta["graphs"]["decoder"]["outputs"], outs):
        np.testing.assert_allclose(v, z[o["name"]], atol=1e-4, rtol=1e-4, err_msg=o["name"])


def test_bilinear_equals_the_scripts_pips2_sampling():
    """The paper's scripts sample the query descriptor with (a copy of) pips2's
    bilinear_sample2d: floor corners, indices clipped to the map, weights from the unclipped
    corners. Written out here from that definition; equal to ours everywhere, the last row /
    column and points outside the map included."""
    import numpy as np

    from pointst3r_net.tracker import sample_bilinear

    rng = np.random.default_rng(0)
    H, W, C = 7, 9, 5
    fmap = rng.normal(size=(H, W, C)).astype(np.float32)
    pts = np.concatenate([
        rng.uniform(-2, [W + 1, H + 1], size=(200, 2)),
        [[W - 1, H - 1], [W - 1, 0.3], [0.2, H - 1], [0, 0], [W - 1.5, H - 1.25], [-0.4, 3.5], [W - 0.6, 2.0]],
    ]).astype(np.float32)

    def pips2(x, y):
        x0, y0 = np.floor(x), np.floor(y)
        x1, y1 = x0 + 1, y0 + 1
        cx0, cx1 = int(np.clip(x0, 0, W - 1)), int(np.clip(x1, 0, W - 1))
        cy0, cy1 = int(np.clip(y0, 0, H - 1)), int(np.clip(y1, 0, H - 1))
        return ((x1 - x) * (y1 - y) * fmap[cy0, cx0] + (x - x0) * (y1 - y) * fmap[cy0, cx1]
                + (x1 - x) * (y - y0) * fmap[cy1, cx0] + (x - x0) * (y - y0) * fmap[cy1, cx1])

    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
    want = np.stack([pips2(x, y) for x, y in pts])
    got = sample_bilinear(fmap, pts)
    assert np.abs(got[inside] - want[inside]).max() < 1e-5
    # Outside the map pips2 extrapolates from the clipped (equal) corners: the clamped value
    # along the clipped axis, the same as clamping first.
    assert np.abs(got - want).max() < 1e-5
