"""Prior correction of the visibility head after training with the balanced BCE.

    python -m pointst3r_net calibrate-vis --checkpoint RUN/last.pth --data TRAIN [--packed P] \
        --out RUN/calibrated.pth [--pairs 150 --seed 99]

The balanced BCE (losses.balanced_bce) weighs visible and occluded pixels 1/2 each, so the head
learns the log-likelihood ratio of the two classes as if they were equally likely: sigmoid(logit)
> 0.5 then calls "occluded" far more often than the data warrants when most points stay visible
(70 % of valid pixels of training pairs; 72.5 % of val track points). Bayes' rule gives the
posterior under the real prior pi by adding logit(pi) to the logit. This measures pi on training
pairs (never on val), the share of view-1 pixels with depth that are visible in view 2, over
the training pair distribution (uniform strides, no augmentation), and adds logit(pi) to the
output bias of both views' visibility heads (every sub-pixel row: a constant shift of the
logits). The checkpoint records what was done under `vis_prior`.
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
import torch

from .data import SynthDataset, load_pair


def visible_share(ds: SynthDataset, width: int, height: int, pairs: int, seed: int, strides) -> float:
    rng = np.random.default_rng(seed)
    vis = tot = 0
    for _ in range(pairs):
        tg = load_pair(ds, rng, width, height, strides, augment=False, stride_weights="uniform")
        m = tg["valid1"]
        vis += int(tg["vis1"][m].sum())
        tot += int(m.sum())
    if tot == 0:
        raise ValueError("no valid pixels in the sampled pairs")
    return vis / tot


def shift_vis_bias(state: dict, logit: float) -> list:
    """Adds `logit` to every `downstream_head*.head_vis.fc2.bias` in a state dict (in place)."""
    keys = [k for k in state if k.endswith("head_vis.fc2.bias")]
    if not keys:
        raise ValueError("the checkpoint has no visibility heads (head_vis.fc2.bias)")
    for k in keys:
        state[k] = state[k] + logit
    return keys


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net calibrate-vis", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True, help="the training dataset (never the evaluation set)")
    ap.add_argument("--packed")
    ap.add_argument("--out", required=True)
    ap.add_argument("--pairs", type=int, default=150)
    ap.add_argument("--seed", type=int, default=99)
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists():
        raise SystemExit(f"error: {out} exists: choose another --out")
    ck = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    if "vis_prior" in ck:
        raise SystemExit(f"error: {a.checkpoint} is already prior-corrected ({ck['vis_prior']})")
    cfg = ck.get("config") or {}
    ds = SynthDataset(a.data, packed=a.packed)
    pi = visible_share(ds, int(cfg.get("width", 256)), int(cfg.get("height", 192)), a.pairs, a.seed,
                       list(range(1, ds.frames)))
    logit = math.log(pi / (1 - pi))
    keys = shift_vis_bias(ck["model"], logit)
    ck["vis_prior"] = {"visible_share": pi, "logit": logit, "pairs": a.pairs, "seed": a.seed,
                       "data": str(a.data), "keys": keys}
    ck.pop("optimizer", None)
    tmp = out.with_suffix(out.suffix + ".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, out)
    print(f"visible share {pi:.4f} over {a.pairs} training pairs: logit {logit:+.4f} added to {len(keys)} biases; wrote {out}")


if __name__ == "__main__":
    main()
