"""Run the reference tracker (tracker.py, the paper's procedure) over a pointst3r-synth dataset
and write predictions in the layout `pointst3r eval --predictions` scores.

  python -m pointst3r_net track --checkpoint RUN/last.pth --data ../data/val \\
      --queries QUERIES.npz --out PREDS.npz [--config small] [--videos N] [--threads 2]

QUERIES.npz is any predictions file `pointst3r eval --write-predictions` wrote for the same
dataset and query mode (its `<video>/query_points`, normalised (t, y, x), fix the queries and
their order). Frames are resized with Pillow's LANCZOS (what PointSt3R's loader and the Rust
runtime use, byte-exact) to the model's input size, aspect ratio not kept. Predicted tracks go
back as raster-normalised (x, y): matched pixel j -> (j + 0.5) / W_in.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .checkpoint import load_checkpoint
from .config import get_config
from .model import build_model, normalise_image
from .tracker import track_video


def load_frames(video_dir: Path, w: int, h: int) -> np.ndarray:
    files = sorted((video_dir / "frames").glob("*.png"))
    if not files:
        raise SystemExit(f"error: {video_dir / 'frames'}: no PNG frames")
    out = []
    for f in files:
        img = Image.open(f).convert("RGB")
        if img.size != (w, h):
            img = img.resize((w, h), Image.LANCZOS)
        out.append(np.asarray(img))
    x = torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2)
    return normalise_image(x).numpy()


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net track", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--config", default="small", choices=["small", "full", "tiny"])
    ap.add_argument("--data", required=True, help="pointst3r-synth dataset root")
    ap.add_argument("--queries", required=True, help="predictions .npz giving <video>/query_points")
    ap.add_argument("--out", required=True)
    ap.add_argument("--videos", type=int, default=None, help="only the first N videos")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--force", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists() and not a.force:
        raise SystemExit(f"error: {out} exists (pass --force to replace it)")
    torch.set_num_threads(a.threads)
    cfg = get_config(a.config)
    net = build_model(cfg)
    print(load_checkpoint(net, a.checkpoint).summary())
    net.eval()
    q = np.load(a.queries)
    names = sorted({k.split("/")[0] for k in q.files if k.endswith("/query_points")})
    if a.videos is not None:
        names = names[: a.videos]
    res = {}
    t0 = time.time()
    for n, name in enumerate(names):
        qp = q[f"{name}/query_points"].astype(np.float32)  # (t, y, x) normalised
        frames = load_frames(Path(a.data) / name, cfg.width, cfg.height)
        queries = np.stack([qp[:, 0], qp[:, 2] * cfg.width - 0.5, qp[:, 1] * cfg.height - 0.5], 1)
        r = track_video(net, frames, queries, with_3d=False)
        tr = r["tracks"].astype(np.float64)
        tracks = np.stack([(tr[..., 0] + 0.5) / cfg.width, (tr[..., 1] + 0.5) / cfg.height], -1)
        # the query frame holds the query point itself (normalised as given)
        for i, (t, y, x) in enumerate(qp):
            tracks[i, int(t)] = (x, y)
        res[f"{name}/query_points"] = qp
        res[f"{name}/tracks"] = tracks.astype(np.float32)
        res[f"{name}/occluded"] = ~r["visible"]
        print(f"[{n + 1}/{len(names)}] {name}: {len(qp)} queries, {frames.shape[0]} frames, "
              f"{time.time() - t0:.0f} s", flush=True)
    tmp = out.with_name(out.name + ".partial.npz")
    np.savez(tmp, **res)
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
