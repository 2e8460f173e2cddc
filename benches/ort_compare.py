#!/usr/bin/env python3
"""Our Rust runtime (tract) against onnxruntime on the same ONNX graphs of a model bundle.

Both run the tracker's encode-once schedule on the same synthetic frames and queries: the
encoder once per frame, the decoder once per (query frame, target frame) pair, the query
descriptors bilinearly sampled from view 1 and matched by cosine argmax against every pixel of
view 2 (onnxruntime side: numpy, as models/pointst3r_net/tracker.py), the visibility logit read
at the query pixel. The naive schedule (both images of every pair encoded) is timed too, for
reference. Prints per-frame times, ours / theirs, and how often the two agree on the tracks.

    models/.venv/bin/python benches/ort_compare.py --model out/small_random
    models/.venv/bin/python benches/ort_compare.py --model out/small_random --frames 8 --queries 1024 --threads 2

Ours is `target/release/examples/bench_frames` (built here with `cargo build --release --example
bench_frames` unless --no-build). All times are medians over --repeats, in milliseconds.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="out/small_random", help="bundle folder (model.json + ONNX graphs)")
    ap.add_argument("--frames", type=int, default=8, help="frames: query frame 0 + frames-1 targets")
    ap.add_argument("--queries", type=int, default=64, help="queries, all in frame 0")
    ap.add_argument("--threads", type=int, default=1, choices=[1, 2],
                    help="onnxruntime intra-op threads and numpy's BLAS threads; ours: frames / pairs "
                         "in flight in the encode-once schedule (tract runs each graph on one thread)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of every measurement")
    ap.add_argument("--no-build", action="store_true", help="use the existing bench_frames binary")
    ap.add_argument("--no-naive", action="store_true", help="skip the naive schedule")
    ap.add_argument("--json", help="also write all numbers to this file")
    return ap.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    # Before numpy is imported: its BLAS pool must match the thread budget.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(ARGS.threads)

import numpy as np  # noqa: E402


def cpu_name() -> str:
    name, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            if key.strip() == "model name" and name is None:
                name = val.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(val.split())
    except OSError:
        pass
    name = name or platform.processor() or "unknown CPU"
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "amx_tile") if f in flags]
    return f"{name} ({os.cpu_count()} logical CPUs; {', '.join(isa) or 'no AVX flags'})"


def frame(f: int, w: int, h: int) -> np.ndarray:
    """[h, w, 3] uint8: the same hash as examples/bench_frames.rs (uint32 arithmetic wraps)."""
    x = np.arange(w, dtype=np.uint32)[None, :, None]
    y = np.arange(h, dtype=np.uint32)[:, None, None]
    c = np.arange(3, dtype=np.uint32)[None, None, :]
    with np.errstate(over="ignore"):
        k = (x * np.uint32(73856093)) ^ (y * np.uint32(19349663)) ^ ((np.uint32(f * 3) + c) * np.uint32(83492791))
        k ^= k >> np.uint32(13)
        k = k * np.uint32(0x5BD1E995)
        k ^= k >> np.uint32(15)
    return (k & np.uint32(255)).astype(np.uint8)


def sample_bilinear(fmap: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """As tracker.sample_bilinear: fmap [H,W,C], pts [Q,2] (x,y), centres at integers."""
    H, W = fmap.shape[:2]
    x = np.clip(pts[:, 0], 0, W - 1).astype(np.float32)
    y = np.clip(pts[:, 1], 0, H - 1).astype(np.float32)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    top = fmap[y0, x0] * (1 - wx) + fmap[y0, x1] * wx
    bot = fmap[y1, x0] * (1 - wx) + fmap[y1, x1] * wx
    return (top * (1 - wy) + bot * wy).astype(np.float32)


def cosine_argmax(qd: np.ndarray, desc_t: np.ndarray, chunk: int = 256) -> np.ndarray:
    """As tracker.cosine_argmax without the second-best score (which the tracker does not use),
    queries in chunks of 256 so 1024 queries do not materialise a 200 MB similarity matrix.
    -> flat argmax index per query (first maximum)."""
    D = desc_t.shape[-1]
    t = desc_t.reshape(-1, D)
    t = t / np.maximum(np.linalg.norm(t, axis=1), 1e-8)[:, None]
    q = qd / np.maximum(np.linalg.norm(qd, axis=1), 1e-8)[:, None]
    return np.concatenate([np.argmax(q[i : i + chunk] @ t.T, axis=1) for i in range(0, len(q), chunk)])


class OrtTracker:
    def __init__(self, bundle: Path, threads: int):
        import onnxruntime as ort

        t0 = time.perf_counter()
        self.manifest = json.loads((bundle / "model.json").read_text())
        g = self.manifest["graphs"]
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        prov = ["CPUExecutionProvider"]
        self.enc = ort.InferenceSession(str(bundle / g["encoder"]["file"]), so, providers=prov)
        self.dec = ort.InferenceSession(str(bundle / g["decoder"]["file"]), so, providers=prov)
        self.load_s = time.perf_counter() - t0
        self.ort_version = ort.__version__
        inp = self.manifest["input"]
        self.w, self.h = inp["width"], inp["height"]
        self.mean = np.asarray(inp["mean"], np.float32)
        self.std = np.asarray(inp["std"], np.float32)
        self.enc_in = self.enc.get_inputs()[0].name
        self.dec_in = [i.name for i in self.dec.get_inputs()]
        self.dec_out = [o.name for o in self.dec.get_outputs()]

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        x = ((rgb.astype(np.float32) / 255.0 - self.mean) / self.std).transpose(2, 0, 1)[None]
        return self.enc.run(None, {self.enc_in: np.ascontiguousarray(x)})[0]

    def decode(self, tq: np.ndarray, tt: np.ndarray) -> dict:
        vals = self.dec.run(None, {self.dec_in[0]: tq, self.dec_in[1]: tt})
        return dict(zip(self.dec_out, vals))

    def track_pair(self, tq, tt, pts):
        """One target frame: decode, sample, match, visibility. -> xy [Q,2] int, visible [Q]."""
        r = self.decode(tq, tt)
        d1, d2 = r["desc1"][0], r["desc2"][0]
        if d1.shape[-1] != self.manifest["desc_dim"]:  # planar [C,H,W] graphs
            d1, d2 = d1.transpose(1, 2, 0), d2.transpose(1, 2, 0)
        idx = cosine_argmax(sample_bilinear(d1, pts), d2)
        xy = np.stack([idx % self.w, idx // self.w], axis=1)
        if "vis1" in r:
            qp = np.floor(np.stack([np.clip(pts[:, 0], 0, self.w - 1), np.clip(pts[:, 1], 0, self.h - 1)], 1)).astype(np.int64)
            vis = r["vis1"][0][qp[:, 1], qp[:, 0]] > 0.0
        else:
            vis = np.ones(len(pts), bool)
        return xy, vis


def ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def run_ort(bundle: Path, frames_n: int, q: int, repeats: int, threads: int, naive: bool) -> dict:
    trk = OrtTracker(bundle, threads)
    w, h = trk.w, trk.h
    frames = [frame(f, w, h) for f in range(frames_n)]
    i = np.arange(q)
    pts = np.stack([(i * 37) % w, (i * 11) % h], axis=1).astype(np.float32)
    enc, dec, pair, video, nv = [], [], [], [], []
    tracks = vis = None
    for r in range(repeats):
        tv = time.perf_counter()
        toks = []
        for f in frames:
            te = time.perf_counter()
            toks.append(trk.encode(f))
            enc.append(ms(te))
        res = [trk.track_pair(toks[0], toks[t], pts) for t in range(1, frames_n)]
        video.append(ms(tv))
        if r == 0:
            tracks = np.concatenate([x for x, _ in res])
            vis = np.concatenate([v for _, v in res])
        for t in range(1, frames_n):
            td = time.perf_counter()
            trk.decode(toks[0], toks[t])
            dec.append(ms(td))
            tp = time.perf_counter()
            trk.track_pair(toks[0], toks[t], pts)
            pair.append(ms(tp))
        if naive:
            for t in range(1, frames_n):
                tn = time.perf_counter()
                trk.track_pair(trk.encode(frames[0]), trk.encode(frames[t]), pts)
                nv.append(ms(tn))
        print(f"onnxruntime: repeat {r + 1}/{repeats} done", file=sys.stderr)
    video_ms = float(np.median(video))
    return {
        "runtime": f"onnxruntime {trk.ort_version} (CPUExecutionProvider), numpy {np.__version__}",
        "threads": threads,
        "load_s": trk.load_s,
        "encode_ms": float(np.median(enc)),
        "decode_ms": float(np.median(dec)),
        "pair_ms": float(np.median(pair)),
        "video_ms": video_ms,
        "per_frame_ms": video_ms / (frames_n - 1),
        "naive_per_frame_ms": float(np.median(nv)) if naive else None,
        "tracks": tracks,
        "visible": vis,
    }


def run_ours(a) -> dict:
    exe = ROOT / "target" / "release" / "examples" / "bench_frames"
    if not a.no_build:
        print("building: cargo build --release --example bench_frames", file=sys.stderr)
        subprocess.run(["cargo", "build", "--release", "--example", "bench_frames"], cwd=ROOT, check=True)
    if not exe.exists():
        sys.exit(f"{exe} not found: run `cargo build --release --example bench_frames`")
    cmd = [str(exe), "--model", str(a.model), "--frames", str(a.frames), "--queries", str(a.queries),
           "--repeats", str(a.repeats), "--threads", str(a.threads)]
    if a.no_naive:
        cmd.append("--no-naive")
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    r["tracks"] = np.asarray(r["tracks"], np.int64).reshape(-1, 2)
    r["visible"] = np.asarray(r["visible"], bool)
    return r


def main(a) -> None:
    bundle = Path(a.model).resolve()
    if not (bundle / "model.json").is_file():
        sys.exit(f"{bundle}: not a model bundle (no model.json)")
    if a.frames < 2 or a.queries < 1 or a.repeats < 1:
        sys.exit("need --frames >= 2, --queries >= 1, --repeats >= 1")
    a.model = bundle
    load_before = os.getloadavg()[0]
    ours = run_ours(a)
    theirs = run_ort(bundle, a.frames, a.queries, a.repeats, a.threads, not a.no_naive)
    m = json.loads((bundle / "model.json").read_text())
    agree = float(np.mean(np.all(ours["tracks"] == theirs["tracks"], axis=1)))
    vagree = float(np.mean(ours["visible"] == theirs["visible"]))
    within1 = float(np.mean(np.max(np.abs(ours["tracks"] - theirs["tracks"]), axis=1) <= 1))

    print(f"CPU: {cpu_name()}")
    print(f"load average (1 min) before / after: {load_before:.2f} / {os.getloadavg()[0]:.2f} "
          f"(other jobs on the machine make every number noisy)")
    print(f"bundle: {m['name']} ({m['input']['width']}x{m['input']['height']}, {m['precision']}) at {bundle}")
    print(f"video: {a.frames} frames (query frame 0 + {a.frames - 1} targets), {a.queries} queries, "
          f"medians over {a.repeats} repeats")
    print(f"ours:   {ours['runtime']}, tracker threads={ours['threads']}, matcher {ours.get('matcher_isa')}")
    print(f"theirs: {theirs['runtime']}, intra_op_num_threads={theirs['threads']}")
    if a.threads > 1:
        print(f"note: tract runs each graph on one thread in this build, so ours uses {a.threads} threads only "
              f"in the encode-once schedule row ({a.threads} frames / pairs in flight); its other rows are "
              f"one thread. onnxruntime uses {a.threads} intra-op threads in every row.")
    rows = [
        ("load (s)", "load_s"),
        ("encoder, per frame", "encode_ms"),
        ("decoder, per pair", "decode_ms"),
        ("target frame: decode+match (ms)", "pair_ms"),
        ("encode-once schedule, per target frame", "per_frame_ms"),
        ("naive schedule, per target frame", "naive_per_frame_ms"),
    ]
    print(f"\n{'ms unless stated':40s} {'ours':>10s} {'onnxruntime':>12s} {'ours/theirs':>12s}")
    for label, key in rows:
        o, t = ours.get(key), theirs.get(key)
        if o is None or t is None:
            continue
        print(f"{label:40s} {o:10.2f} {t:12.2f} {o / t:12.2f}")
    print(f"\ntracks: identical argmax pixel {100 * agree:.1f}%, within 1 px {100 * within1:.1f}%, "
          f"visibility agrees {100 * vagree:.1f}% (of {len(ours['visible'])} query x target frames)")
    if a.json:
        strip = lambda r: {k: v for k, v in r.items() if k not in ("tracks", "visible")}  # noqa: E731
        Path(a.json).write_text(json.dumps({
            "cpu": cpu_name(), "model": m["name"], "frames": a.frames, "queries": a.queries,
            "repeats": a.repeats, "threads": a.threads, "ours": strip(ours), "onnxruntime": strip(theirs),
            "track_agreement": agree, "track_within_1px": within1, "visibility_agreement": vagree,
        }, indent=2))


if __name__ == "__main__":
    main(ARGS)
