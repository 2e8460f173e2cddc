"""Why did a track leave its point? For one query, the reference tracker's pair (query frame,
target frame) per target frame: where the cosine argmax lands, its score, and the cosine at the
query's own pixel (what `--viterbi-stay` offers the decoder), so a jump shows whether the point's
own pixel lost to a distractor by a little (a decoding question) or by a lot (the model's).

    python models/tools/query_cosine.py --checkpoint runs/warm.pth --frames data/vtest400 \\
        --query 264,234 --targets 1,2,3,10

Frames: a folder of PNGs (`track --frames` layout), resized to the model's input as
`python -m pointst3r_net track` does; the query is (x, y) in frame pixels (raster convention)
at `--query-frame` (0). Prints one row per target frame, positions in frame pixels.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def load_pngs(folder: Path, w: int, h: int):
    """-> (normalised [T,3,h,w] float32, the frames' width, height)."""
    import torch
    from PIL import Image

    from pointst3r_net.model import normalise_image

    files = sorted(folder.glob("*.png"))
    if not files:
        raise SystemExit(f"error: {folder}: no PNG frames")
    imgs, size = [], None
    for f in files:
        try:
            img = Image.open(f).convert("RGB")
        except OSError as e:
            raise SystemExit(f"error: {f}: not a readable image ({e})")
        if size is None:
            size = img.size
        elif img.size != size:
            raise SystemExit(f"error: {f}: {img.size[0]}x{img.size[1]}, the first frame is {size[0]}x{size[1]}")
        imgs.append(np.asarray(img.resize((w, h), Image.LANCZOS) if img.size != (w, h) else img))
    x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)
    return normalise_image(x).numpy(), size


def query_cosines(net, frames, query_frame: int, qxy, targets):
    """frames [T,3,h,w]; qxy (x, y) in model pixels (centres at integers). -> one dict per target:
    argmax (x, y) model pixel, its cosine, and the cosine at the query's pixel (rounded)."""
    import torch

    from pointst3r_net.tracker import sample_bilinear

    h, w = frames.shape[2:]
    px, py = int(np.clip(round(qxy[0]), 0, w - 1)), int(np.clip(round(qxy[1]), 0, h - 1))
    rows = []
    for t in targets:
        with torch.no_grad():
            out = net(torch.from_numpy(frames[query_frame:query_frame + 1]), torch.from_numpy(frames[t:t + 1]),
                      pointmap=False)
        d1, d2 = out["desc1"][0].numpy(), out["desc2"][0].numpy()
        q = sample_bilinear(d1, np.array([qxy], np.float32))[0]
        q = q / max(float(np.linalg.norm(q)), 1e-8)
        sim = (d2 / np.maximum(np.linalg.norm(d2, axis=-1, keepdims=True), 1e-8)) @ q
        jy, jx = divmod(int(np.argmax(sim)), w)
        rows.append({"target": int(t), "argmax": (jx, jy), "score": float(sim[jy, jx]),
                     "at_query": float(sim[py, px])})
    return rows


def main(argv=None):
    import torch

    from pointst3r_net.checkpoint import load_checkpoint
    from pointst3r_net.config import get_config
    from pointst3r_net.model import build_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--config", default="small", choices=["small", "full", "tiny"])
    ap.add_argument("--frames", required=True, help="folder of PNG frames")
    ap.add_argument("--query", required=True, help="x,y in frame pixels (raster convention)")
    ap.add_argument("--query-frame", type=int, default=0)
    ap.add_argument("--targets", required=True, help="comma-separated target frames")
    a = ap.parse_args(argv)
    try:
        qx, qy = (float(v) for v in a.query.split(","))
        targets = [int(v) for v in a.targets.split(",")]
    except ValueError:
        raise SystemExit(f"error: --query {a.query!r} / --targets {a.targets!r}: expected x,y and t1,t2,...")
    torch.set_num_threads(1)
    cfg = get_config(a.config)
    net = build_model(cfg)
    load_checkpoint(net, a.checkpoint)
    net.eval()
    frames, (W, H) = load_pngs(Path(a.frames), cfg.width, cfg.height)
    T = len(frames)
    for t in [a.query_frame, *targets]:
        if not 0 <= t < T:
            raise SystemExit(f"error: frame {t} out of range: {a.frames} has {T} frames")
    if not (0 <= qx <= W and 0 <= qy <= H):
        raise SystemExit(f"error: --query {a.query}: outside the {W}x{H} frames")
    sx, sy = cfg.width / W, cfg.height / H
    rows = query_cosines(net, frames, a.query_frame, (qx * sx - 0.5, qy * sy - 0.5), targets)
    print("| target frame | argmax (frame px) | its cosine | cosine at the query's pixel |")
    print("|---|---|---|---|")
    for r in rows:
        jx, jy = r["argmax"]
        print(f"| {r['target']} | ({(jx + 0.5) / sx:.1f}, {(jy + 0.5) / sy:.1f}) | {r['score']:.3f} | {r['at_query']:.3f} |")


if __name__ == "__main__":
    main()
