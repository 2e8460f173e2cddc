"""Pointmap (3D path) quality of model bundles on a pointst3r-synth dataset, side by side:
the bundles' own encoder, decoder and pointmap graphs (onnxruntime) on the same fixed frame
pairs, scored against the exact ground truth.

    models/.venv/bin/python models/tools/pointmap_quality.py --data data/val \
        --bundles models/pointst3r-small,out/new-bundle [--pairs 48 --seed 7]

Per pair (full frames, no augmentation, strides 1..T-1 uniform), over pixels with depth:
* `regr`: the training regression error: mean Euclidean distance between the predicted and the
  true pointmap after each is divided by its mean distance to the origin over both views (the
  scale-invariant L21 of Regr3D), view 1 and view 2 (in view 1's camera) averaged;
* `rel_depth`: median |z_pred / s - z_true| / z_true of view 1, s the median ratio (scale
  aligned);
* `inlier_3pct`: share of view-1 pixels whose scale-aligned 3D point is within 3 % of the true
  point's distance.
Lower is better for the first two, higher for the last. Prints a markdown table (mean over pairs).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pointst3r_net.data import SynthDataset, load_pair  # noqa: E402


def sessions(bundle: Path):
    import onnxruntime as ort

    meta = json.loads((bundle / "model.json").read_text())
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = {k: ort.InferenceSession(str(bundle / meta["graphs"][k]["file"]), so, providers=["CPUExecutionProvider"])
         for k in ("encoder", "decoder", "pointmap")}
    return meta, s


def norm_img(rgb):
    x = rgb.astype(np.float32).transpose(2, 0, 1)[None] / 255.0
    return (x - 0.5) / 0.5


def run_bundle(s, img1, img2):
    t1 = s["encoder"].run(["tokens"], {"image": norm_img(img1)})[0]
    t2 = s["encoder"].run(["tokens"], {"image": norm_img(img2)})[0]
    h1, h2 = s["decoder"].run(["hooks1", "hooks2"], {"tokens1": t1, "tokens2": t2})
    out = s["pointmap"].run(["pts3d1", "pts3d2"], {"tokens1": t1, "tokens2": t2, "hooks1": h1, "hooks2": h2})
    return out[0][0], out[1][0]


def scores(p1, p2, tg):
    v1, v2 = tg["valid1"], tg["valid2"]
    g1, g2 = tg["pts1"], tg["pts2"]

    def nrm(a, b):
        d = np.linalg.norm(a[v1], axis=-1).sum() + np.linalg.norm(b[v2], axis=-1).sum()
        return max(d / max(1, v1.sum() + v2.sum()), 1e-8)

    fp, fg = nrm(p1, p2), nrm(g1, g2)
    e1 = np.linalg.norm(p1[v1] / fp - g1[v1] / fg, axis=-1)
    e2 = np.linalg.norm(p2[v2] / fp - g2[v2] / fg, axis=-1)
    regr = 0.5 * (e1.mean() + e2.mean())
    zp, zg = p1[v1][:, 2], g1[v1][:, 2]
    ok = np.isfinite(zp) & (zp > 0)
    if ok.sum() == 0:
        return regr, np.nan, 0.0
    s = np.median(zp[ok] / zg[ok])
    rel = np.median(np.abs(zp[ok] / s - zg[ok]) / zg[ok])
    d = np.linalg.norm(p1[v1] / s - g1[v1], axis=-1)
    inl = float(np.mean(d < 0.03 * np.linalg.norm(g1[v1], axis=-1)))
    return float(regr), float(rel), inl


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--bundles", required=True, help="comma-separated bundle folders")
    ap.add_argument("--pairs", type=int, default=48)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args(argv)
    ds = SynthDataset(a.data)
    bundles = [Path(b) for b in a.bundles.split(",") if b]
    runs = [sessions(b) for b in bundles]
    W, H = runs[0][0]["input"]["width"], runs[0][0]["input"]["height"]
    rng = np.random.default_rng(a.seed)
    pairs = [load_pair(ds, rng, W, H, list(range(1, ds.frames)), augment=False, stride_weights="uniform")
             for _ in range(a.pairs)]
    print(f"{a.pairs} pairs of {a.data} (seed {a.seed}), {W}x{H}")
    print("| bundle | regr (lower) | rel_depth (lower) | inlier_3pct (higher) |")
    print("|---|---|---|---|")
    for b, (meta, s) in zip(bundles, runs):
        rs = np.array([scores(*run_bundle(s, tg["img1"], tg["img2"]), tg) for tg in pairs])
        m = np.nanmean(rs, axis=0)
        print(f"| {b} | {m[0]:.4f} | {m[1]:.4f} | {100 * m[2]:.1f} % |", flush=True)


if __name__ == "__main__":
    main()
