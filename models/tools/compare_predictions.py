"""Compare two predictions files (the `pointst3r eval --predictions` layout) point by point.

  python tools/compare_predictions.py A.npz B.npz [--videos N] [--tol PX]

For every video in both files: the share of (query, frame) points whose tracks agree within
--tol model-independent pixels of the 256-wide evaluation scale (default 1e-3, i.e. the same
argmax pixel), and the share of equal occlusion flags.
"""
import argparse

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--tol", type=float, default=1e-3)
    a = ap.parse_args()
    za, zb = np.load(a.a), np.load(a.b)
    names = sorted({k.split("/")[0] for k in za.files} & {k.split("/")[0] for k in zb.files})
    same = occ = total = 0
    for n in names:
        ta, tb = za[f"{n}/tracks"] * 256, zb[f"{n}/tracks"] * 256
        if ta.shape != tb.shape:
            raise SystemExit(f"{n}: shapes {ta.shape} vs {tb.shape}")
        d = np.abs(ta - tb).max(-1)
        s = int((d <= a.tol).sum())
        o = int((za[f"{n}/occluded"] == zb[f"{n}/occluded"]).sum())
        print(f"{n}: same track {s / d.size:.4%}, same occlusion {o / d.size:.4%} of {d.size}")
        same, occ, total = same + s, occ + o, total + d.size
    print(f"all {len(names)} videos: same track {same / total:.4%}, same occlusion {occ / total:.4%} of {total} points")


if __name__ == "__main__":
    main()
