"""Reference PointSt3R tracker (the paper's, "no bells and whistles").

Coordinates are in model-input pixels with pixel centres at integer coordinates: pixel
(row i, col j) is at (x=j, y=i). (formats.md's raster convention puts that centre at
(j+0.5, i+0.5): subtract 0.5 after scaling to the model's input size.)

Per (query frame q, target frame t) pair, query frame as view 1:
  * query descriptor = bilinear sample of desc_q at the float query point; the point is first
    clamped to [0, W-1] x [0, H-1] (border clamped; the same values as the copy of pips2's
    bilinear_sample2d in the paper's scripts, the last row/column and outside points included);
  * cosine similarity with every pixel of desc_t, argmax (first maximum in row-major order)
    -> integer (x, y); no sub-pixel refinement, no reciprocity check, no smoothing;
  * visible = sigmoid(vis_q[int(y), int(x)]) > 0.5 (query view's "visible in the other view"
    logit at the query pixel, coordinates clamped then truncated, as the evaluation scripts);
  * 3D (query camera frame): query = pts3d_q at the query pixel, target = pts3d_t (view 2's
    pts3d_in_other_view) at the argmax pixel.
"""
from __future__ import annotations

import numpy as np


def clamp_points(points: np.ndarray, H: int, W: int) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    return np.stack([np.clip(p[:, 0], 0, W - 1), np.clip(p[:, 1], 0, H - 1)], axis=1).astype(np.float32)


def query_pixel(points: np.ndarray, H: int, W: int) -> np.ndarray:
    """Integer (x, y) of the query pixel: clamp then truncate (int())."""
    p = clamp_points(points, H, W)
    return np.floor(p).astype(np.int64)


def sample_bilinear(fmap: np.ndarray, points: np.ndarray) -> np.ndarray:
    """fmap [H,W,C], points [Q,2] (x,y), centres at integers, border clamped -> [Q,C] (float32)."""
    H, W = fmap.shape[:2]
    p = clamp_points(points, H, W)
    x, y = p[:, 0], p[:, 1]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    wx = (x - x0).astype(np.float32)[:, None]
    wy = (y - y0).astype(np.float32)[:, None]
    f = fmap.astype(np.float32)
    top = f[y0, x0] * (1 - wx) + f[y0, x1] * wx
    bot = f[y1, x0] * (1 - wx) + f[y1, x1] * wx
    return (top * (1 - wy) + bot * wy).astype(np.float32)


def cosine_argmax(qdesc: np.ndarray, desc_t: np.ndarray):
    """qdesc [Q,D], desc_t [H,W,D] -> xy [Q,2] int64, best sim [Q], second-best sim [Q] (float32)."""
    H, W, D = desc_t.shape
    t = desc_t.reshape(-1, D).astype(np.float32)
    tn = np.maximum(np.linalg.norm(t, axis=1), 1e-8)
    qn = np.maximum(np.linalg.norm(qdesc, axis=1), 1e-8)
    sim = (qdesc.astype(np.float32) @ t.T) / qn[:, None] / tn[None, :]
    idx = np.argmax(sim, axis=1)  # first maximum
    best = sim[np.arange(len(idx)), idx]
    s2 = sim.copy()
    s2[np.arange(len(idx)), idx] = -np.inf
    second = s2.max(axis=1) if s2.shape[1] > 1 else np.full_like(best, -np.inf)
    xy = np.stack([idx % W, idx // W], axis=1).astype(np.int64)
    return xy, best.astype(np.float32), second.astype(np.float32)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


def track_pair(desc_q, desc_t, points, vis_q=None, pts3d_q=None, pts3d_t=None) -> dict:
    """One pair. desc_* [H,W,D]; points [Q,2]; vis_q [H,W] logits; pts3d_* [H,W,3]."""
    H, W = desc_q.shape[:2]
    qd = sample_bilinear(desc_q, points)
    xy, best, second = cosine_argmax(qd, desc_t)
    qp = query_pixel(points, H, W)
    out = {"qdesc": qd, "xy": xy, "sim": best, "sim_second": second, "query_pixel": qp}
    if vis_q is not None:
        out["vis_prob"] = sigmoid(vis_q[qp[:, 1], qp[:, 0]]).astype(np.float32)
        out["visible"] = out["vis_prob"] > 0.5
    if pts3d_q is not None:
        out["p3d_query"] = pts3d_q[qp[:, 1], qp[:, 0]].astype(np.float32)
    if pts3d_t is not None:
        out["p3d_target"] = pts3d_t[xy[:, 1], xy[:, 0]].astype(np.float32)
    return out


def run_pair(net, tok_q, tok_t, pointmap: bool):
    import torch

    with torch.no_grad():
        r = net.forward_tokens(tok_q, tok_t, pointmap=pointmap)
    return {k: v[0].numpy() for k, v in r.items()}


def track_video(net, frames, queries, with_3d: bool = True) -> dict:
    """frames: normalised float [T,3,H,W] (torch or numpy) at the model's input size;
    queries: [Q,3] (t, x, y) in model-pixel coordinates (centres at integers).
    -> tracks [Q,T,2] float32 (query frame: the query point itself), visible [Q,T] bool,
       tracks_3d [Q,T,3] (query camera frame) if with_3d."""
    import torch

    frames = torch.as_tensor(np.asarray(frames, dtype=np.float32))
    queries = np.asarray(queries, dtype=np.float32).reshape(-1, 3)
    T = frames.shape[0]
    Q = queries.shape[0]
    tracks = np.zeros((Q, T, 2), np.float32)
    visible = np.zeros((Q, T), bool)
    tracks3d = np.zeros((Q, T, 3), np.float32)
    net = net.eval()
    with torch.no_grad():
        toks = [net.encode(frames[i : i + 1]) for i in range(T)]  # each frame encoded once
    for qt in sorted(set(int(t) for t in queries[:, 0])):
        sel = np.nonzero(queries[:, 0].astype(int) == qt)[0]
        pts = queries[sel, 1:3]
        for t in range(T):
            if t == qt:
                tracks[sel, t] = pts
                visible[sel, t] = True
                continue
            r = run_pair(net, toks[qt], toks[t], pointmap=with_3d)
            res = track_pair(r["desc1"], r["desc2"], pts, r.get("vis1"),
                             r.get("pts3d1") if with_3d else None, r.get("pts3d2") if with_3d else None)
            tracks[sel, t] = res["xy"].astype(np.float32)
            visible[sel, t] = res["visible"] if "visible" in res else True
            if with_3d:
                tracks3d[sel, t] = res["p3d_target"]
                tracks3d[sel, qt] = res["p3d_query"]
    out = {"tracks": tracks, "visible": visible}
    if with_3d:
        out["tracks_3d"] = tracks3d
    return out
