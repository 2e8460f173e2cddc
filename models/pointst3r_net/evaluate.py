"""Quick pair-level check of a model on a pointst3r-synth dataset (not the benchmark: that is
`pointst3r eval` in Rust). For random frame pairs, tracks up to --points visible dense
correspondences with the reference tracker and reports delta_avg (fraction within 1, 2, 4, 8,
16 model pixels, averaged), split static / dynamic, and visibility accuracy.

  python -m pointst3r_net.evaluate --data SYNTH_DIR [--checkpoint PTH] [--config small]
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .config import get_config
from .data import SynthDataset, load_pair
from .model import build_model, normalise_image
from .tracker import track_pair

THRESHOLDS = (1, 2, 4, 8, 16)


def evaluate(net, ds, pairs: int = 8, points: int = 256, seed: int = 123, strides=(10, 30, 50)) -> dict:
    cfg = net.cfg
    net = net.eval()
    rng = np.random.default_rng(seed)
    hits = {"static": [], "dynamic": []}
    vis_ok = []
    for _ in range(pairs):
        tg = load_pair(ds, rng, cfg.width, cfg.height, list(strides), augment=False)
        i1 = normalise_image(torch.from_numpy(tg["img1"]).permute(2, 0, 1)[None])
        i2 = normalise_image(torch.from_numpy(tg["img2"]).permute(2, 0, 1)[None])
        with torch.no_grad():
            r = net(i1, i2, pointmap=False)
        W = cfg.width
        n = len(tg["m1"])
        if n == 0:
            continue
        sel = rng.choice(n, min(points, n), replace=False)
        m1, m2, dyn = tg["m1"][sel], tg["m2"][sel], tg["mdyn"][sel]
        q = np.stack([m1 % W, m1 // W], 1).astype(np.float32)
        gt = np.stack([m2 % W, m2 // W], 1).astype(np.float32)
        res = track_pair(r["desc1"][0].numpy(), r["desc2"][0].numpy(), q,
                         r["vis1"][0].numpy() if "vis1" in r else None)
        d = np.linalg.norm(res["xy"] - gt, axis=1)
        within = np.stack([d < t for t in THRESHOLDS], 1).mean(1)
        hits["dynamic"].extend(within[dyn].tolist())
        hits["static"].extend(within[~dyn].tolist())
        if "visible" in res:
            # visibility over all valid pixels of view 1
            valid = np.nonzero(tg["valid1"].reshape(-1))[0]
            vs = rng.choice(valid, min(points, len(valid)), replace=False)
            qq = np.stack([vs % W, vs // W], 1).astype(np.float32)
            rv = track_pair(r["desc1"][0].numpy(), r["desc2"][0].numpy(), qq, r["vis1"][0].numpy())
            vis_ok.extend((rv["visible"] == tg["vis1"].reshape(-1)[vs]).tolist())
    out = {k: (100 * float(np.mean(v)) if v else None) for k, v in hits.items()}
    allv = hits["static"] + hits["dynamic"]
    out["all"] = 100 * float(np.mean(allv)) if allv else None
    out["n_static"], out["n_dynamic"] = len(hits["static"]), len(hits["dynamic"])
    out["vis_acc"] = 100 * float(np.mean(vis_ok)) if vis_ok else None
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net.evaluate")
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint")
    ap.add_argument("--config", default="small", choices=["small", "full", "tiny"])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--points", type=int, default=256)
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = build_model(get_config(a.config))
    if a.checkpoint:
        print(load_checkpoint(net, a.checkpoint).summary())
    print(json.dumps(evaluate(net, SynthDataset(a.data), a.pairs, a.points, a.seed), indent=2))


if __name__ == "__main__":
    main()
