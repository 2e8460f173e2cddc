"""Photo probe: how precisely a model's descriptors match on real photographs under a known motion.

Pairs of views of photographs on a plane (`pointst3r_net/planes.py`: two cameras, exact
sub-pixel correspondences, colour jitter per view), drawn with a fixed seed from a folder of
photographs the model was *not* trained on as planes; a grid of view 1's pixels is matched by
the reference tracker (cosine argmax over the whole of view 2, the paper's two-frame step) and
scored against the exact match: the share within 1 / 2 / 4 / 8 px and the median error, model
pixels. Issue 23's question (fine localisation on real photos), asked of any checkpoint in a
minute.

    python tools/photo_probe.py --photos ../data/photos --checkpoint ../runs/warm.pth [more.pth ...]
    python tools/photo_probe.py --photos ../data/photos --teacher disk --weights-dir ../data/teachers

`--teacher disk|xfeat` scores a pretrained local feature's dense descriptors on the same pairs
with the same matching (XFeat's 1/8-resolution map upsampled bilinearly): the line to reach.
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
from pointst3r_net.model import build_model, normalise_image  # noqa: E402
from pointst3r_net.planes import PhotoPlanes  # noqa: E402
from pointst3r_net.tracker import track_pair  # noqa: E402

THRESHOLDS = (1, 2, 4, 8)


def make_pairs(photos: PhotoPlanes, W: int, H: int, n: int, seed: int, step: int):
    """-> [(img1, img2, queries [Q,2] pixel indices, truth [Q,2] pixel-index coordinates)]."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        tg = photos.load_pair(rng, W, H, augment=True)
        y, x = np.divmod(tg["m1"], W)
        on_grid = (x % step == step // 2) & (y % step == step // 2)
        q = np.stack([x[on_grid], y[on_grid]], 1).astype(np.float32)
        # m2xy is raster-convention (pixel x covers [x, x + 1)); pixel indices are centres
        truth = tg["m2xy"][on_grid] - 0.5
        out.append((tg["img1"], tg["img2"], q, truth))
    return out


def net_descriptors(net):
    def run(img1, img2):
        i1 = normalise_image(torch.from_numpy(img1).permute(2, 0, 1)[None])
        i2 = normalise_image(torch.from_numpy(img2).permute(2, 0, 1)[None])
        with torch.no_grad():
            r = net(i1, i2, pointmap=False)
        return r["desc1"][0].numpy(), r["desc2"][0].numpy()

    return run


def teacher_descriptors(teacher):
    import torch.nn.functional as F

    def run(img1, img2):
        H, W = img1.shape[:2]
        f = torch.from_numpy(teacher(np.stack([img1, img2]))).permute(0, 3, 1, 2)
        if f.shape[-2:] != (H, W):
            f = F.interpolate(f, size=(H, W), mode="bilinear", align_corners=False)
        f = F.normalize(f, dim=1).permute(0, 2, 3, 1).numpy()
        return f[0], f[1]

    return run


def probe(describe, pairs) -> dict:
    errs = []
    for img1, img2, q, truth in pairs:
        d1, d2 = describe(img1, img2)
        xy = track_pair(d1, d2, q, None)["xy"]
        errs.append(np.linalg.norm(xy - truth, axis=1))
    e = np.concatenate(errs)
    res = {f"lt{t}": float(np.mean(e < t)) for t in THRESHOLDS}
    res.update(median=float(np.median(e)), points=int(e.size))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photos", required=True, help="folder of photographs (held out from `train --photos`)")
    ap.add_argument("--checkpoint", nargs="*", default=[])
    ap.add_argument("--teacher", choices=["disk", "xfeat"], help="also score this pretrained local feature")
    ap.add_argument("--weights-dir", help="with --teacher: the teachers' folder (tools/teachers.py)")
    ap.add_argument("--config", default="small")
    ap.add_argument("--pairs", type=int, default=32)
    ap.add_argument("--grid", type=int, default=8, help="query grid step, model pixels")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--plot", help="PNG: within 2 / 8 px against the training pairs of each checkpoint (snapshots "
                    "carry `pairs`; others count as 0), one line per run folder")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = get_config(a.config)
    pairs = make_pairs(PhotoPlanes(a.photos), cfg.width, cfg.height, a.pairs, a.seed, a.grid)
    out = {}
    print("| checkpoint | " + " | ".join(f"< {t} px" for t in THRESHOLDS) + " | median px | points |")
    print("|---|" + "---|" * (len(THRESHOLDS) + 2))
    runs = [(ck, None) for ck in a.checkpoint] + ([(a.teacher, a.teacher)] if a.teacher else [])
    if not runs:
        ap.error("give --checkpoint and / or --teacher")
    for ck, teacher in runs:
        if teacher:
            from pointst3r_net.teacher import TEACHERS

            if not a.weights_dir:
                ap.error("--teacher needs --weights-dir")
            describe = teacher_descriptors(TEACHERS[teacher](Path(a.weights_dir), 1.0))
        else:
            net = build_model(cfg)
            load_checkpoint(net, ck)
            net.eval()
            describe = net_descriptors(net)
        r = probe(describe, pairs)
        out[ck] = r
        cells = [f"{100 * r[f'lt{t}']:.1f}" for t in THRESHOLDS]
        print(f"| {ck} | " + " | ".join(cells) + f" | {r['median']:.2f} | {r['points']} |", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    if a.plot:
        plot(out, a.plot)


def plot(results: dict, path: str):
    """One line per run folder (a checkpoint without `pairs`, e.g. an imported bundle, is the
    common start at 0 pairs of every line; a teacher is a horizontal line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs, start, flat = {}, None, {}
    for ck, r in results.items():
        if ck in ("disk", "xfeat"):
            flat[ck] = r
            continue
        pairs = torch.load(ck, map_location="cpu", weights_only=True).get("pairs")
        if pairs is None:
            start = r
            continue
        runs.setdefault(Path(ck).parent.name, []).append((int(pairs), r))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, title in ((axes[0], "lt2", "within 2 px"), (axes[1], "lt8", "within 8 px")):
        for i, (name, pts) in enumerate(sorted(runs.items())):
            pts = sorted(pts, key=lambda p: p[0])
            if start is not None:
                pts = [(0, start)] + pts
            ax.plot([p for p, _ in pts], [100 * r[key] for _, r in pts], "o-", color=f"C{i}", label=name)
        for j, (name, r) in enumerate(flat.items()):
            ax.axhline(100 * r[key], color="k", ls=":" if j else "--", label=f"{name} (pretrained)")
        ax.set_xlabel("training pairs")
        ax.set_ylabel(f"% of points {title}")
        ax.set_title(f"photo probe: {title}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
