"""Golden files for the Rust tests (``python -m pointst3r_net golden --out golden``).

Writes (all small, deterministic):
  tiny/                 bundle of the 'tiny' config (64x48, random weights, seed 0)
  tiny_pair.npz         one image pair through the tiny bundle: inputs, tokens, every graph output
  tracker_cases.npz     matcher/tracker cases on synthetic descriptor maps (no network)
  tiny_video.npz        a 5-frame synthetic video tracked end to end with the tiny model
See golden/README.md (written alongside) for every key.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .config import get_config
from .export import DecoderGraph, PointmapGraph, export_bundle
from .model import build_model
from .tracker import track_pair, track_video

SEED = 0


def _normalise(rgb_u8: np.ndarray) -> np.ndarray:
    """[H,W,3] or [T,H,W,3] uint8 -> [.., 3, H, W] float32 (rgb/255-0.5)/0.5."""
    x = rgb_u8.astype(np.float32) / 255.0
    x = (x - 0.5) / 0.5
    return np.moveaxis(x, -1, -3).astype(np.float32)


def synthetic_video(T: int, H: int, W: int, seed: int) -> np.ndarray:
    """Smooth random texture; a bright square moves right while the camera pans left."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(H // 4 + 4, W // 4 + 8, 3)).astype(np.float32)
    base = np.kron(base, np.ones((4, 4, 1), np.float32))
    frames = []
    for t in range(T):
        f = base[:H, 2 * t : 2 * t + W].copy()
        x0 = 8 + 5 * t
        f[16:28, x0 : x0 + 12] = [250, 230, 40]
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return np.stack(frames)


def tracker_cases(seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    H, W, D = 12, 16, 24
    dq = rng.standard_normal((H, W, D)).astype(np.float32)
    dq /= np.linalg.norm(dq, axis=-1, keepdims=True)
    # target: the query map shifted by (+3, +1) with noise, renormalised
    dt = np.roll(dq, shift=(1, 3), axis=(0, 1)) + 0.08 * rng.standard_normal((H, W, D)).astype(np.float32)
    dt /= np.linalg.norm(dt, axis=-1, keepdims=True)
    dt = dt.astype(np.float32)
    vis_q = rng.standard_normal((H, W)).astype(np.float32) * 3
    p3q = rng.standard_normal((H, W, 3)).astype(np.float32)
    p3t = rng.standard_normal((H, W, 3)).astype(np.float32)
    pts = np.array(
        [[0, 0], [5, 4], [5.5, 4.25], [7.75, 2.5], [15, 11], [14.6, 10.9], [-3, 2], [20, 5.5], [3.2, -1], [0.49, 11.99]],
        dtype=np.float32,
    )
    r = track_pair(dq, dt, pts, vis_q, p3q, p3t)
    return {
        "desc_q": dq, "desc_t": dt, "vis_q": vis_q, "pts3d_q": p3q, "pts3d_t": p3t, "queries": pts,
        "qdesc": r["qdesc"], "xy": r["xy"].astype(np.int32), "sim": r["sim"], "sim_second": r["sim_second"],
        "query_pixel": r["query_pixel"].astype(np.int32), "vis_prob": r["vis_prob"], "visible": r["visible"],
        "p3d_query": r["p3d_query"], "p3d_target": r["p3d_target"],
    }


def write_golden(out_dir) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = get_config("tiny")
    torch.manual_seed(SEED)
    net = build_model(cfg, init="random").eval()
    export_bundle(net, out / "tiny", name="pointst3r-tiny-golden-fp32",
                  source={"checkpoint": None, "note": f"random initialisation, torch.manual_seed({SEED}), golden files only"})

    T = 5
    video = synthetic_video(T, cfg.height, cfg.width, seed=3)
    frames = _normalise(video)
    img1, img2 = torch.from_numpy(frames[0:1]), torch.from_numpy(frames[3:4])
    with torch.no_grad():
        t1, t2 = net.encode(img1), net.encode(img2)
        dec = DecoderGraph(net)(t1, t2)
        pm = PointmapGraph(net)(t1, t2, dec[-2], dec[-1])
    meta = json.loads((out / "tiny" / "model.json").read_text())
    pair = {"rgb1": video[0], "rgb2": video[3], "image1": frames[0:1], "image2": frames[3:4],
            "tokens1": t1.numpy(), "tokens2": t2.numpy()}
    for o, v in zip(meta["graphs"]["decoder"]["outputs"], dec):
        pair[o["name"]] = v.numpy()
    for o, v in zip(meta["graphs"]["pointmap"]["outputs"], pm):
        pair[o["name"]] = v.numpy()
    np.savez_compressed(out / "tiny_pair.npz", **pair)

    np.savez_compressed(out / "tracker_cases.npz", **tracker_cases())

    queries = np.array([[0, 10.0, 20.0], [0, 40.5, 30.25], [2, 25.0, 21.0], [4, 63.0, 47.0], [0, 0.0, 0.0]], np.float32)
    res = track_video(net, frames, queries, with_3d=True)
    # similarity margins so a Rust test can skip near-ties (fp32 rounding may flip an argmax)
    margins = np.full((len(queries), T), np.inf, np.float32)
    with torch.no_grad():
        toks = [net.encode(torch.from_numpy(frames[i : i + 1])) for i in range(T)]
        for qi, (qt, x, y) in enumerate(queries):
            for t in range(T):
                if t == int(qt):
                    continue
                r = net.forward_tokens(toks[int(qt)], toks[t], pointmap=False)
                tp = track_pair(r["desc1"][0].numpy(), r["desc2"][0].numpy(), np.array([[x, y]], np.float32))
                margins[qi, t] = tp["sim"][0] - tp["sim_second"][0]
    np.savez_compressed(out / "tiny_video.npz", frames=video, queries=queries, tracks=res["tracks"],
                        visible=res["visible"], tracks_3d=res["tracks_3d"], sim_margin=margins)
    (out / "README.md").write_text(README)
    return {"dir": str(out)}


README = """# Golden files from the PyTorch reference (`python -m pointst3r_net golden --out golden`)

Regenerate from `models/`: `.venv/bin/python -m pointst3r_net golden --out golden`. Deterministic
(fixed seeds, CPU fp32). Coordinates: model-input pixels, pixel centres at integer coordinates
(pixel row i, col j is at x=j, y=i). Maps are NHWC / [H,W].

## tiny/  (bundle, config 'tiny': 64x48 input, 4x3 tokens, random weights)
model.json + encoder.onnx / decoder.onnx / pointmap.onnx with external data. Same graph
interface as every bundle (see models/README.md).

## tiny_pair.npz  (frame 0 as view 1, frame 3 of tiny_video as view 2)
rgb1, rgb2 u8 [48,64,3]; image1, image2 f32 [1,3,48,64] = (rgb/255-0.5)/0.5 (NCHW);
tokens1, tokens2 f32 [1,12,64] (encoder outputs); desc1, desc2 f32 [1,48,64,24];
desc_conf1/2, vis1/2 f32 [1,48,64]; hooks1/2 f32 [1,3,12,32]; pts3d1/2 f32 [1,48,64,3];
conf1/2 f32 [1,48,64]. PyTorch vs onnxruntime agree to ~1e-5 absolute; use atol 1e-4
(relative 1e-4 for values above 1).

## tracker_cases.npz  (matcher / tracker only, no network; H=12, W=16, D=24)
desc_q, desc_t f32 [12,16,24] (unit); vis_q f32 [12,16] logits; pts3d_q, pts3d_t f32 [12,16,3];
queries f32 [10,2] (x,y), including points outside the image (border clamped) and on the last
row/column. Expected: qdesc f32 [10,24] (bilinear sample of desc_q, not renormalised);
xy i32 [10,2] argmax of cosine similarity over desc_t (first maximum in row-major order);
sim, sim_second f32 [10] best and second-best cosine; query_pixel i32 [10,2] = floor(clamp(q));
vis_prob f32 [10] = sigmoid(vis_q[query_pixel]); visible b1 [10] = vis_prob > 0.5;
p3d_query f32 [10,3] = pts3d_q[query_pixel]; p3d_target f32 [10,3] = pts3d_t[xy].

## tiny_video.npz  (end-to-end with the tiny bundle)
frames u8 [5,48,64,3]; queries f32 [5,3] (t, x, y); tracks f32 [5,5,2] (the query frame holds
the query point itself); visible b1 [5,5]; tracks_3d f32 [5,5,3] in the query camera frame;
sim_margin f32 [5,5] best minus second-best cosine per (query, frame) (inf on the query frame):
compare tracks only where the margin is above ~1e-4.
"""


MODEL_README = """
## {name}_clip.npz  (the committed model on the bundled clip, `--model-checkpoint`)
Written by `python -m pointst3r_net golden --model-checkpoint CKPT --clip ../assets/clip
--name {name}`. frames u8 [6,H,W,3]: the clip's first 6 JPEGs decoded by Pillow and resized with
Pillow's LANCZOS to the model's input size; pair (frame 0 as view 1, frame 5 as view 2):
pixels i64 [4096] flat indices, desc1_at, desc2_at f32 [4096,24] the descriptors there, vis1
f32 [H,W] logits; queries f32 [Q,3] (t, x, y) model pixels; tracks f32 [Q,6,2], visible b1
[Q,6], sim_margin f32 [Q,6] from the reference tracker (2D).
"""


def write_model_golden(checkpoint: str, clip: str, out: str, name: str, config: str = "small") -> dict:
    from PIL import Image

    from .checkpoint import load_checkpoint

    out = Path(out)
    cfg = get_config(config)
    net = build_model(cfg)
    load_checkpoint(net, checkpoint)
    net.eval()
    files = sorted(Path(clip).glob("*.jpg"))[:6]
    if len(files) < 6:
        raise SystemExit(f"error: {clip}: needs at least 6 .jpg frames")
    frames = np.stack([np.asarray(Image.open(f).convert("RGB").resize((cfg.width, cfg.height), Image.LANCZOS))
                       for f in files])
    x = _normalise(frames)
    with torch.no_grad():
        t0 = net.encode(torch.from_numpy(x[0:1]))
        t5 = net.encode(torch.from_numpy(x[5:6]))
        r = net.forward_tokens(t0, t5, pointmap=False)
    rng = np.random.default_rng(SEED)
    hw = cfg.width * cfg.height
    pix = np.sort(rng.choice(hw, 4096, replace=False))
    d1 = r["desc1"][0].reshape(hw, -1).numpy()[pix]
    d2 = r["desc2"][0].reshape(hw, -1).numpy()[pix]
    rows = [ln.split(",") for ln in (Path(clip) / "queries.csv").read_text().splitlines()
            if ln and not ln.startswith("#") and not ln.startswith("t,")]
    sx = cfg.width / Image.open(files[0]).size[0]
    sy = cfg.height / Image.open(files[0]).size[1]
    q = [[float(t), float(a) * sx - 0.5, float(b) * sy - 0.5] for t, a, b in rows]
    q += [[3.0, 100.25, 50.5], [5.0, 200.0, 150.75]]
    queries = np.array(q, np.float32)
    res = track_video(net, x, queries, with_3d=False)
    T = len(files)
    margins = np.full((len(queries), T), np.inf, np.float32)
    with torch.no_grad():
        toks = [net.encode(torch.from_numpy(x[i : i + 1])) for i in range(T)]
        for qi, (qt, qx, qy) in enumerate(queries):
            for t in range(T):
                if t != int(qt):
                    rr = net.forward_tokens(toks[int(qt)], toks[t], pointmap=False)
                    tp = track_pair(rr["desc1"][0].numpy(), rr["desc2"][0].numpy(), np.array([[qx, qy]], np.float32))
                    margins[qi, t] = tp["sim"][0] - tp["sim_second"][0]
    np.savez_compressed(out / f"{name}_clip.npz", frames=frames, pixels=pix.astype(np.int64), desc1_at=d1,
                        desc2_at=d2, vis1=r["vis1"][0].numpy(), queries=queries, tracks=res["tracks"],
                        visible=res["visible"], sim_margin=margins)
    readme = out / "README.md"
    text = readme.read_text() if readme.exists() else README
    section = MODEL_README.format(name=name)
    if section.strip() not in text:
        readme.write_text(text.rstrip() + "\n" + section)
    return {"file": str(out / f"{name}_clip.npz")}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net golden")
    ap.add_argument("--out", default="golden")
    ap.add_argument("--model-checkpoint", help="also (only) write <name>_clip.npz for this trained checkpoint")
    ap.add_argument("--clip", default="../assets/clip")
    ap.add_argument("--name", default="small")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    if a.model_checkpoint:
        print(write_model_golden(a.model_checkpoint, a.clip, a.out, a.name))
    else:
        print(write_golden(a.out))


if __name__ == "__main__":
    main()
