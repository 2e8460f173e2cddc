"""Pretrained local features as a pairwise tracker: the teacher peers of issue 23.

For each query, the teacher's dense descriptor at the query point (bilinear) is matched by cosine
similarity against every pixel of each target frame (global argmax, the same decoding as our
tracker's; no temporal model, no visibility: every point is called visible). XFeat's 64-d map is
at 1/8 of its input and is upsampled bilinearly to the frame before matching; DISK's 128-d map is
at full resolution. Queries and output in the `--predictions` layout of `pointst3r eval`, like
`lk_tracker.py`; the teacher weights come from `models/tools/teachers.py` (never committed).

    pointst3r eval --dataset data/val --tracker static --write-predictions queries.npz
    python models/baselines/feature_tracker.py --teacher xfeat --weights-dir data/teachers \
        --dataset data/val --queries queries.npz --out xfeat.npz
    pointst3r eval --dataset data/val --predictions xfeat.npz

It prints the teacher's CPU seconds per frame (descriptor extraction, then matching) at the end.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pointst3r_net.teacher import TEACHERS  # noqa: E402


def dense_map(teacher, rgb):
    """[T,H,W,3] uint8 -> [T,C,H,W] float32 unit descriptors at full frame resolution."""
    maps = []
    for s in range(0, len(rgb), 4):
        f = torch.from_numpy(teacher(rgb[s:s + 4])).permute(0, 3, 1, 2)
        if f.shape[-2:] != rgb.shape[1:3]:
            # cell centres at (i + 0.5) * stride: align_corners=False upsampling keeps them there
            f = F.interpolate(f, size=rgb.shape[1:3], mode="bilinear", align_corners=False)
        maps.append(F.normalize(f, dim=1))
    return torch.cat(maps)


def track_video(maps, queries):
    """maps [T,C,H,W]; queries [n,3] (t, y, x) pixels, raster convention -> tracks [n,T,2] (x, y)."""
    T, C, H, W = maps.shape
    n = len(queries)
    tracks = np.zeros((n, T, 2), np.float32)
    qt = np.round(queries[:, 0]).astype(int)
    for t0 in np.unique(qt):
        rows = np.nonzero(qt == t0)[0]
        # bilinear sample at the query (raster -> grid_sample's normalised, align_corners=False)
        gx = torch.from_numpy(queries[rows, 2] / W * 2 - 1).float()
        gy = torch.from_numpy(queries[rows, 1] / H * 2 - 1).float()
        grid = torch.stack([gx, gy], -1)[None, None]
        d = F.normalize(F.grid_sample(maps[t0:t0 + 1], grid, mode="bilinear", align_corners=False)[0, :, 0].T, dim=1)
        for t in range(T):
            sim = d @ maps[t].reshape(C, -1)
            am = sim.argmax(1).numpy()
            tracks[rows, t, 0] = am % W + 0.5
            tracks[rows, t, 1] = am // W + 0.5
        tracks[rows, t0] = np.stack([queries[rows, 2], queries[rows, 1]], 1)
    return tracks


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--teacher", required=True, choices=sorted(TEACHERS))
    ap.add_argument("--weights-dir", required=True)
    ap.add_argument("--scale", type=float, default=1.0, help="input upscaling before the teacher")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    if os.path.exists(a.out):
        sys.exit(f"{a.out}: already exists")
    torch.set_num_threads(a.threads)
    teacher = TEACHERS[a.teacher](Path(a.weights_dir), a.scale)
    meta = json.load(open(os.path.join(a.dataset, "dataset.json")))
    q = np.load(a.queries)
    out, t_feat, t_match, frames_n = {}, 0.0, 0.0, 0
    for name in meta["videos"]:
        d = os.path.join(a.dataset, name, "frames")
        files = sorted(f for f in os.listdir(d) if f.endswith(".png"))
        rgb = np.stack([np.asarray(Image.open(os.path.join(d, f)).convert("RGB")) for f in files])
        h, w = rgb.shape[1:3]
        t0 = time.process_time()
        with torch.inference_mode():
            maps = dense_map(teacher, rgb)
        t1 = time.process_time()
        qp = q[f"{name}/query_points"].astype(np.float64)
        pix = np.stack([qp[:, 0], qp[:, 1] * h, qp[:, 2] * w], axis=1)
        with torch.inference_mode():
            tracks = track_video(maps, pix)
        t_feat += t1 - t0
        t_match += time.process_time() - t1
        frames_n += len(rgb)
        tracks[..., 0] /= w
        tracks[..., 1] /= h
        out[f"{name}/query_points"] = qp.astype(np.float32)
        out[f"{name}/tracks"] = tracks.astype(np.float32)
        out[f"{name}/occluded"] = np.zeros(tracks.shape[:2], bool)
        print(f"{name}: {len(qp)} queries", file=sys.stderr)
    np.savez(a.out, **out)
    print(f"{a.teacher}: CPU s per frame: descriptors {t_feat / frames_n:.3f}, matching {t_match / frames_n:.3f} "
          f"({frames_n} frames, {a.threads} thread(s))")


if __name__ == "__main__":
    main()
