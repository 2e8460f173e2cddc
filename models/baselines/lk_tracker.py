"""OpenCV pyramidal Lucas-Kanade, the classical tracker a user would try first, as a baseline.

Chained frame to frame from each query frame, forwards to the last frame and backwards to the
first, with a forward-backward check per step for occlusion. The queries come from a predictions
file written by `pointst3r eval --write-predictions` (so the rows are exactly tapnet's query
order), and the output is a predictions file in the same layout, for `pointst3r eval
--predictions`. Reads our synthetic format (docs/formats.md).

    pointst3r eval --dataset data/val --tracker static --write-predictions queries.npz
    python models/baselines/lk_tracker.py --dataset data/val --queries queries.npz --out lk.npz
    pointst3r eval --dataset data/val --predictions lk.npz
"""
import argparse
import json
import os
import sys

import cv2
import numpy as np

WIN = 21          # LK window (pixels)
LEVELS = 4        # pyramid levels above the base
FB_MAX = 1.5      # forward-backward error (pixels) above which a step counts as occluded


def lk_step(prev, nxt, pts):
    """Tracks pts (float32 [n,2], pixel-centre coordinates) from prev to nxt; returns new points
    and a per-point ok flag (LK status and forward-backward error)."""
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p = pts.reshape(-1, 1, 2).astype(np.float32)
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(prev, nxt, p, None, winSize=(WIN, WIN), maxLevel=LEVELS, criteria=crit)
    bwd, st2, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, fwd, None, winSize=(WIN, WIN), maxLevel=LEVELS, criteria=crit)
    fb = np.linalg.norm(bwd.reshape(-1, 2) - pts, axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < FB_MAX)
    return fwd.reshape(-1, 2), ok


def track_video(frames, queries):
    """frames: list of grey uint8 [H,W]; queries: [n,3] (t, y, x) in pixels, raster convention.
    Returns tracks [n,T,2] (x, y) raster convention and occluded [n,T]."""
    T = len(frames)
    n = len(queries)
    tracks = np.zeros((n, T, 2), np.float32)
    occluded = np.zeros((n, T), bool)
    qt = np.round(queries[:, 0]).astype(int)
    for t0 in np.unique(qt):
        rows = np.nonzero(qt == t0)[0]
        # Raster convention -> OpenCV's pixel-centre convention: subtract 0.5.
        start = np.stack([queries[rows, 2], queries[rows, 1]], axis=1).astype(np.float32) - 0.5
        tracks[rows, t0] = start + 0.5
        for direction in (1, -1):
            pts = start.copy()
            lost = np.zeros(len(rows), bool)
            t = t0
            while 0 <= t + direction < T:
                nxt, ok = lk_step(frames[t], frames[t + direction], pts)
                t += direction
                h, w = frames[t].shape
                inside = (nxt[:, 0] >= -0.5) & (nxt[:, 0] < w - 0.5) & (nxt[:, 1] >= -0.5) & (nxt[:, 1] < h - 0.5)
                # A point that failed keeps its last position; it is occluded while it fails.
                pts = np.where(ok[:, None], nxt, pts)
                lost = ~(ok & inside)
                tracks[rows, t] = pts + 0.5
                occluded[rows, t] = lost
    return tracks, occluded


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="a pointst3r synth dataset folder")
    ap.add_argument("--queries", required=True, help="predictions .npz giving <video>/query_points")
    ap.add_argument("--out", required=True, help="predictions .npz to write")
    a = ap.parse_args(argv)
    if os.path.exists(a.out):
        sys.exit(f"{a.out}: already exists")
    meta = json.load(open(os.path.join(a.dataset, "dataset.json")))
    q = np.load(a.queries)
    out = {}
    for name in meta["videos"]:
        d = os.path.join(a.dataset, name, "frames")
        files = sorted(f for f in os.listdir(d) if f.endswith(".png"))
        frames = [cv2.imread(os.path.join(d, f), cv2.IMREAD_GRAYSCALE) for f in files]
        h, w = frames[0].shape
        qp = q[f"{name}/query_points"].astype(np.float64)
        pix = np.stack([qp[:, 0], qp[:, 1] * h, qp[:, 2] * w], axis=1)
        tracks, occ = track_video(frames, pix)
        tracks[..., 0] /= w
        tracks[..., 1] /= h
        out[f"{name}/query_points"] = qp.astype(np.float32)
        out[f"{name}/tracks"] = tracks.astype(np.float32)
        out[f"{name}/occluded"] = occ
        print(f"{name}: {len(qp)} queries", file=sys.stderr)
    np.savez(a.out, **out)


if __name__ == "__main__":
    main()
