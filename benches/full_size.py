#!/usr/bin/env python3
"""Per-target-frame latency of model bundle variants (fp32 / fp16 / int8), ours (tract) and
onnxruntime on the same graphs and the same schedule, with the fraction of the CPU's fp32 peak.

Made for the full-size network at 512x384 (`python -m pointst3r_net export --config full`), works
on any bundle. The schedule is streaming tracking with the query frame's encoding cached: the
query frame is encoded once (untimed), then every target frame costs
  2D: encoder(target) + decoder(query tokens, target tokens) + matching (64 queries)
  3D: the same + the pointmap graph (DPT heads of both views).
Ours: `target/release/examples/bench_frames --stream-only --three-d`, `--threads` frames / pairs
in flight (tract runs each graph on one thread). onnxruntime: `--threads` intra-op threads, one
graph at a time, matching in numpy (as benches/ort_compare.py). Frames are the shared synthetic
noise frames, queries all in frame 0.

    models/.venv/bin/python benches/full_size.py --models out/full,out/full-fp16,out/full-int8
    models/.venv/bin/python benches/full_size.py --models out/full --frames 3 --no-ort

GFLOP per target frame come from models/pointst3r_net/flops.py for the bundle's config (needs
torch: run it with models/.venv/bin/python). The fp32 peak is cores x clock x FLOP per cycle
(AVX-512: 2 FMA ports x 16 lanes x 2 = 64; AVX2: 32), the clock from /proc/cpuinfo (the nominal
clock: a turbo clock makes the true peak higher and the fractions lower); --peak-gflops overrides.
An int8 variant's fraction uses the same fp32 FLOP count: it says how far past fp32 speed it got.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True, help="comma-separated bundle folders; the first is the reference")
    ap.add_argument("--frames", type=int, default=5, help="query frame + frames-1 target frames")
    ap.add_argument("--queries", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2, choices=[1, 2])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-ort", action="store_true", help="skip onnxruntime")
    ap.add_argument("--no-3d", action="store_true", help="skip the pointmap graph")
    ap.add_argument("--no-build", action="store_true", help="use the existing bench_frames binary")
    ap.add_argument("--peak-gflops", type=float, help="fp32 peak of the machine (default: from /proc/cpuinfo)")
    ap.add_argument("--json", help="also write every number to this file")
    return ap.parse_args()


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(ARGS.threads)

import numpy as np  # noqa: E402

sys.path.insert(0, str(ROOT / "benches"))
sys.path.insert(0, str(ROOT / "models"))
from ort_compare import OrtTracker, cosine_argmax, cpu_name, frame, sample_bilinear  # noqa: E402


def cpu_peak_gflops(threads: int) -> tuple[float, str]:
    mhz, flags = None, set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        key, _, val = line.partition(":")
        if key.strip() == "cpu MHz" and mhz is None:
            mhz = float(val)
        elif key.strip() == "flags" and not flags:
            flags = set(val.split())
    per_cycle = 64 if "avx512f" in flags else 32 if "fma" in flags else 8
    ghz = (mhz or 0) / 1000
    return threads * ghz * per_cycle, f"{threads} cores x {ghz:.2f} GHz x {per_cycle} FLOP/cycle"


def gflops(bundle: Path) -> dict:
    from pointst3r_net.config import NetConfig
    from pointst3r_net.flops import count_flops

    c = json.loads((bundle / "model.json").read_text())["config"]
    fields = {k: v for k, v in c.items() if k in NetConfig.__dataclass_fields__}
    fields["dpt_layer_dims"] = tuple(fields["dpt_layer_dims"])
    g = {k: v / 1e9 for k, v in count_flops(NetConfig(**fields)).items() if isinstance(v, (int, float))}
    return {"2d": g["per_target_frame_2d"], "3d": g["per_target_frame_3d"],
            "pointmap": g["per_target_frame_3d"] - g["per_target_frame_2d"]}


class OrtStream(OrtTracker):
    def __init__(self, bundle: Path, threads: int, three_d: bool):
        super().__init__(bundle, threads)
        self.pm = None
        if three_d:
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            t0 = time.perf_counter()
            self.pm = ort.InferenceSession(str(bundle / self.manifest["graphs"]["pointmap"]["file"]), so,
                                           providers=["CPUExecutionProvider"])
            self.load_s += time.perf_counter() - t0
            self.pm_in = [i.name for i in self.pm.get_inputs()]

    def target(self, tq, frame_rgb, pts, three_d: bool, times: dict):
        t0 = time.perf_counter()
        tt = self.encode(frame_rgb)
        t1 = time.perf_counter()
        r = self.decode(tq, tt)
        t2 = time.perf_counter()
        d1, d2 = r["desc1"][0], r["desc2"][0]
        idx = cosine_argmax(sample_bilinear(d1, pts), d2)
        xy = np.stack([idx % self.w, idx // self.w], axis=1)
        qp = np.floor(np.stack([np.clip(pts[:, 0], 0, self.w - 1), np.clip(pts[:, 1], 0, self.h - 1)], 1)).astype(np.int64)
        vis = r["vis1"][0][qp[:, 1], qp[:, 0]] > 0.0 if "vis1" in r else np.ones(len(pts), bool)
        t3 = time.perf_counter()
        times.setdefault("encode_ms", []).append((t1 - t0) * 1e3)
        times.setdefault("decode_ms", []).append((t2 - t1) * 1e3)
        times.setdefault("stream_per_frame_ms", []).append((t3 - t0) * 1e3)
        if three_d:
            feed = dict(zip(self.pm_in, [tq, tt, r["hooks1"], r["hooks2"]]))
            self.pm.run(None, feed)
            t4 = time.perf_counter()
            times.setdefault("pointmap_ms", []).append((t4 - t3) * 1e3)
            times.setdefault("stream3d_per_frame_ms", []).append((t4 - t0) * 1e3)
        return xy, vis


def run_ort(bundle: Path, a, three_d: bool) -> dict:
    trk = OrtStream(bundle, a.threads, three_d)
    frames = [frame(f, trk.w, trk.h) for f in range(a.frames)]
    i = np.arange(a.queries)
    pts = np.stack([(i * 37) % trk.w, (i * 11) % trk.h], axis=1).astype(np.float32)
    times: dict = {}
    tracks, vis = [], []
    for r in range(a.repeats):
        tq = trk.encode(frames[0])
        for f in frames[1:]:
            xy, v = trk.target(tq, f, pts, three_d, times)
            if r == 0:
                tracks.append(xy)
                vis.append(v)
        print(f"  onnxruntime repeat {r + 1}/{a.repeats}: {np.median(times['stream_per_frame_ms']):.0f} ms "
              f"per target frame (2D)", file=sys.stderr)
    out = {k: float(np.median(v)) for k, v in times.items()}
    out.update(runtime=f"onnxruntime {trk.ort_version}", load_s=trk.load_s,
               tracks=np.concatenate(tracks), visible=np.concatenate(vis))
    return out


def run_ours(bundle: Path, a, three_d: bool) -> dict:
    exe = ROOT / "target" / "release" / "examples" / "bench_frames"
    cmd = [str(exe), "--model", str(bundle), "--frames", str(a.frames), "--queries", str(a.queries),
           "--repeats", str(a.repeats), "--threads", str(a.threads), "--stream-only"]
    if three_d:
        cmd.append("--three-d")
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    r["tracks"] = np.asarray(r["tracks"], np.int64).reshape(-1, 2)
    r["visible"] = np.asarray(r["visible"], bool)
    return r


def fmt(v, spec="{:9.0f}"):
    return spec.format(v) if isinstance(v, (int, float)) and v == v else f"{'-':>9s}"


def main(a) -> None:
    bundles = [Path(m).resolve() for m in a.models.split(",")]
    for b in bundles:
        if not (b / "model.json").is_file():
            sys.exit(f"{b}: not a model bundle (no model.json)")
    if a.frames < 2 or a.queries < 1 or a.repeats < 1:
        sys.exit("need --frames >= 2, --queries >= 1, --repeats >= 1")
    if not a.no_build:
        print("building: cargo build --release --example bench_frames", file=sys.stderr)
        subprocess.run(["cargo", "build", "--release", "--example", "bench_frames"], cwd=ROOT, check=True)
    peak, peak_how = (a.peak_gflops, "given") if a.peak_gflops else cpu_peak_gflops(a.threads)
    load_before = os.getloadavg()[0]
    results = []
    for b in bundles:
        m = json.loads((b / "model.json").read_text())
        three_d = not a.no_3d and "pointmap" in m["graphs"]
        g = gflops(b)
        print(f"{m['name']}: ours", file=sys.stderr)
        ours = run_ours(b, a, three_d)
        theirs = None
        if not a.no_ort:
            print(f"{m['name']}: onnxruntime", file=sys.stderr)
            theirs = run_ort(b, a, three_d)
        results.append({"bundle": str(b), "name": m["name"], "precision": m.get("precision"), "gflops": g,
                        "ours": ours, "onnxruntime": theirs})

    first = results[0]["bundle"]
    m0 = json.loads((Path(first) / "model.json").read_text())
    print(f"CPU: {cpu_name()}")
    print(f"fp32 peak: {peak:.0f} GFLOP/s ({peak_how})")
    print(f"load average (1 min) before / after: {load_before:.2f} / {os.getloadavg()[0]:.2f}")
    print(f"input {m0['input']['width']}x{m0['input']['height']}; {a.frames - 1} target frames after a cached query "
          f"frame, {a.queries} queries, {a.threads} threads (ours: frames / pairs in flight; onnxruntime: intra-op), "
          f"medians over {a.repeats} repeat(s) x {a.frames - 1} target frames")
    g = results[0]["gflops"]
    print(f"GFLOP per target frame: 2D {g['2d']:.1f}, 3D {g['3d']:.1f} (pointmap graph {g['pointmap']:.1f})\n")
    head = (f"{'variant':28s} {'runtime':12s} {'encoder':>9s} {'decoder':>9s} {'pointmap':>9s} "
            f"{'2D/frame':>9s} {'3D/frame':>9s} {'2D ours/ort':>11s} {'3D ours/ort':>11s} {'2D %peak':>8s}")
    print(head + "\n" + "-" * len(head))
    ref = results[0]["ours"]
    for r in results:
        for who in ("ours", "onnxruntime"):
            x = r[who]
            if x is None:
                continue
            o, t = r["ours"], r["onnxruntime"]
            ratio2 = ratio3 = ""
            if who == "ours" and t is not None:
                ratio2 = f"{o['stream_per_frame_ms'] / t['stream_per_frame_ms']:.2f}"
                if o.get("stream3d_per_frame_ms") and t.get("stream3d_per_frame_ms"):
                    ratio3 = f"{o['stream3d_per_frame_ms'] / t['stream3d_per_frame_ms']:.2f}"
            frac = r["gflops"]["2d"] / (x["stream_per_frame_ms"] / 1e3) / peak
            print(f"{r['name'][:28]:28s} {'tract' if who == 'ours' else 'onnxruntime':12s} "
                  f"{fmt(x.get('encode_ms'))} {fmt(x.get('decode_ms'))} {fmt(x.get('pointmap_ms'))} "
                  f"{fmt(x.get('stream_per_frame_ms'))} {fmt(x.get('stream3d_per_frame_ms'))} "
                  f"{ratio2:>11s} {ratio3:>11s} {100 * frac:7.1f}%")
    print("\n(ms; encoder / decoder / pointmap: one run each, per target frame; 2D/3D per frame: the whole "
          "target frame in the schedule above, matching included)")
    print("\nfidelity to the first variant under tract (argmax pixel of every query x target frame):")
    for r in results[1:]:
        o = r["ours"]
        d = np.max(np.abs(o["tracks"] - ref["tracks"]), axis=1)
        print(f"  {r['name']}: identical {100 * np.mean(d == 0):.1f}%, within 1 px {100 * np.mean(d <= 1):.1f}%, "
              f"within 2 px {100 * np.mean(d <= 2):.1f}%, visibility agrees "
              f"{100 * np.mean(o['visible'] == ref['visible']):.1f}%")
    for r in results:
        t = r["onnxruntime"]
        if t is not None:
            d = np.max(np.abs(r["ours"]["tracks"] - t["tracks"]), axis=1)
            print(f"  {r['name']}: tract vs onnxruntime identical {100 * np.mean(d == 0):.1f}%")
    for r in results:
        print(f"  load: {r['name']}: ours {r['ours']['load_s']:.1f} s" +
              (f", onnxruntime {r['onnxruntime']['load_s']:.1f} s" if r["onnxruntime"] else ""))
    if a.json:
        strip = lambda x: None if x is None else {k: v for k, v in x.items() if k not in ("tracks", "visible")}  # noqa: E731
        Path(a.json).write_text(json.dumps({
            "cpu": cpu_name(), "peak_gflops": peak, "peak": peak_how, "frames": a.frames, "queries": a.queries,
            "threads": a.threads, "repeats": a.repeats,
            "results": [{**{k: v for k, v in r.items() if k not in ("ours", "onnxruntime")},
                         "ours": strip(r["ours"]), "onnxruntime": strip(r["onnxruntime"])} for r in results],
        }, indent=2))


if __name__ == "__main__":
    main(ARGS)
