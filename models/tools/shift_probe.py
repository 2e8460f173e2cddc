"""Translation probe: how a model's descriptors follow a pure image shift.

For a few frames of a synth dataset, view 2 is view 1 moved right by `dx` pixels (model
resolution; the uncovered columns black), and a grid of query pixels is matched by the
reference tracker (cosine argmax over the whole of view 2). The truth is exactly the query
plus (dx, 0), so the table shows whether the descriptors are equivariant below the 16-pixel
patch: a network that only tells patches apart answers "no motion" for dx = 3 (median error
3) and snaps dx = 13 to 16 (median error 3).

    python tools/shift_probe.py --data ../data/val2 --checkpoint ../runs/warm.pth [more.pth ...]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pointst3r_net.checkpoint import load_checkpoint  # noqa: E402
from pointst3r_net.config import get_config  # noqa: E402
from pointst3r_net.data import SynthDataset, load_pair  # noqa: E402
from pointst3r_net.model import build_model, normalise_image  # noqa: E402
from pointst3r_net.tracker import track_pair  # noqa: E402


def shifted(img: np.ndarray, dx: int) -> np.ndarray:
    out = np.zeros_like(img)
    out[:, dx:] = img[:, : img.shape[1] - dx]
    return out


def probe(net, frames, shifts, step: int = 12) -> dict:
    H, W = frames[0].shape[:2]
    res = {}
    for dx in shifts:
        errs = []
        for img in frames:
            ys, xs = np.meshgrid(np.arange(8, H - 8, step), np.arange(8, W - 8 - dx, step), indexing="ij")
            q = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
            i1 = normalise_image(torch.from_numpy(img).permute(2, 0, 1)[None])
            i2 = normalise_image(torch.from_numpy(shifted(img, dx)).permute(2, 0, 1)[None])
            with torch.no_grad():
                r = net(i1, i2, pointmap=False)
            xy = track_pair(r["desc1"][0].numpy(), r["desc2"][0].numpy(), q, None)["xy"]
            errs.append(np.linalg.norm(xy - (q + [dx, 0]), axis=1))
        e = np.concatenate(errs)
        res[dx] = {"lt1": float(np.mean(e < 1)), "lt2": float(np.mean(e < 2)), "median": float(np.median(e)),
                   "points": int(e.size)}
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="pointst3r-synth dataset (frames are taken from it)")
    ap.add_argument("--checkpoint", nargs="+", required=True)
    ap.add_argument("--config", default="small")
    ap.add_argument("--shifts", default="0,3,8,13,24")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = get_config(a.config)
    ds = SynthDataset(a.data)
    rng = np.random.default_rng(0)
    frames = [load_pair(ds, rng, cfg.width, cfg.height, [2], augment=False)["img1"] for _ in range(a.frames)]
    shifts = [int(s) for s in a.shifts.split(",")]
    out = {}
    print("| checkpoint | " + " | ".join(f"dx {s}: < 1 / < 2 px, median" for s in shifts) + " |")
    print("|---|" + "---|" * len(shifts))
    for ck in a.checkpoint:
        net = build_model(cfg)
        load_checkpoint(net, ck)
        net.eval()
        r = probe(net, frames, shifts)
        out[ck] = r
        cells = [f"{100 * r[s]['lt1']:.0f} / {100 * r[s]['lt2']:.0f} %, {r[s]['median']:.1f}" for s in shifts]
        print(f"| {ck} | " + " | ".join(cells) + " |", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
