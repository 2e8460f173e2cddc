"""Where a model's 3D tracks go wrong: per-axis agreement, scale and point error of the 3D tracks
`pointst3r eval --3d --write-predictions` wrote (`<video>/tracks_3d`, each query's query-frame
camera) against a synth video's ground truth brought to the same cameras. Tapnet `first` queries
(the predictions file's order), visible ground truth only.

    python models/tools/pointmap_error.py --dataset data/val2 --predictions out/model_val2.npz --video synth_0000
"""
import argparse
import os

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--predictions", required=True)
    ap.add_argument("--video", required=True)
    a = ap.parse_args()
    pred = np.load(a.predictions)
    xyz = pred[f"{a.video}/tracks_3d"]
    ann = np.load(os.path.join(a.dataset, a.video, "annotations.npz"))
    world, e, occ = ann["tracks_3d"], ann["extrinsics_w2c"], ann["occluded"]
    keep = np.nonzero((~occ).any(1))[0]
    q = (~occ[keep]).argmax(1)
    n, t = xyz.shape[:2]
    if len(keep) != n:
        raise SystemExit(f"{a.predictions}: {n} queries for {a.video}, the dataset's first mode gives {len(keep)}")
    h = np.concatenate([world[keep], np.ones((n, t, 1))], axis=-1)          # [n, T, 4]
    gt = np.einsum("nij,ntj->nti", e[q][:, :3, :], h)                       # query cameras
    vis = ~occ[keep]
    g, p = gt[vis], xyz[vis]
    ok = np.isfinite(p).all(1)
    g, p = g[ok], p[ok]
    for k, axis in enumerate("xyz"):
        print(f"{axis}: correlation with the truth {np.corrcoef(g[:, k], p[:, k])[0, 1]:.2f}")
    s = np.median(np.linalg.norm(g, axis=1)) / np.median(np.linalg.norm(p, axis=1))
    err = np.linalg.norm(p * s - g, axis=1)
    print(f"median scale {s:.3f}; median point error {np.median(err):.2f} at median depth "
          f"{np.median(g[:, 2]):.2f} (ground-truth units)")
    qi = np.array([xyz[i, q[i]] for i in range(n)]) * s
    qg = np.array([gt[i, q[i]] for i in range(n)])
    rel = np.abs(qi[:, 2] - qg[:, 2]) / qg[:, 2]
    print(f"query frame: median relative depth error {np.nanmedian(rel):.2f}")
    rows = np.nonzero(q == 0)[0]
    scales = []
    for f in range(1, t):
        v = vis[rows, f]
        if v.sum() >= 5:
            gg, pp = gt[rows, f][v], xyz[rows, f][v]
            scales.append(np.median(np.linalg.norm(gg, axis=1)) / np.median(np.linalg.norm(pp, axis=1)))
    if scales:
        print(f"per-frame best scale (queries of frame 0): {np.min(scales):.2f} - {np.max(scales):.2f}")


if __name__ == "__main__":
    main()
