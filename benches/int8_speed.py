#!/usr/bin/env python3
"""int8 against fp32 on this CPU, in one run: which int8 kernels pay here.

Runs `examples/bench_frames` (the tracker's encode-once schedule on noise frames, 64 queries)
on the fp32 bundle and on the int8 bundle with each int8 kernel policy
(`POINTST3R_INT8_KERNEL`: `measure`, the default, which picks the fastest of the three per
layer; `ours`; `f32`; `tract`), alternating the variants round after round so that a noisy
machine moves them alike, and prints the medians with each variant's speed-up over fp32 and
the CPU they were measured on.

    python3 benches/int8_speed.py --rounds 5
    python3 benches/int8_speed.py --rounds 5 --threads 1 --tract-f32 --policies measure
    python3 benches/int8_speed.py --fp32 out/full --int8 out/full-int8 --frames 3 --rounds 1

`--tract-f32` adds the fp32 bundle on tract's own f32 kernels (`POINTST3R_TRACT_MATMUL=1`:
no matmul swap, so no fused attention either), the baseline of issue 26's kernels, and a
column of speed-ups over it.

`load_s` is `Bundle::open` + `Network::load` (the int8 kernels' measurement is cached per CPU
after the first load; `--no-cache` measures at every load).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
KEYS = ["load_s", "encode_ms", "decode_ms", "per_frame_ms", "stream_per_frame_ms", "video_ms"]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fp32", default="models/pointst3r-small")
    ap.add_argument("--int8", default="models/pointst3r-small-int8")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--queries", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="bench_frames --repeats")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--policies", default="measure,ours,f32,tract")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--tract-f32", action="store_true",
                    help="add fp32 on tract's f32 kernels (POINTST3R_TRACT_MATMUL=1) as a variant")
    ap.add_argument("--stream-only", action="store_true",
                    help="bench_frames --stream-only (full-size bundles): streaming rows only")
    ap.add_argument("--json", help="write the medians here")
    a = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--example", "bench_frames"], cwd=ROOT,
                   check=True)
    exe = ROOT / "target" / "release" / "examples" / "bench_frames"
    variants = [("fp32", a.fp32, None)] + [
        (f"int8 {p}", a.int8, p) for p in a.policies.split(",") if p
    ]
    if a.tract_f32:
        variants.insert(0, ("fp32, tract's f32 kernels", a.fp32, None))
    runs: dict[str, list[dict]] = {v[0]: [] for v in variants}
    for r in range(a.rounds):
        for name, model, policy in variants:
            env = dict(os.environ)
            env.pop("POINTST3R_INT8_KERNEL", None)
            if policy:
                env["POINTST3R_INT8_KERNEL"] = policy
            if a.no_cache:
                env["POINTST3R_KERNEL_CACHE"] = "off"
            env.pop("POINTST3R_TRACT_MATMUL", None)
            if name.startswith("fp32, tract"):
                env["POINTST3R_TRACT_MATMUL"] = "1"
            cmd = [str(exe), "--model", str(ROOT / model), "--frames", str(a.frames),
                   "--queries", str(a.queries), "--repeats", str(a.repeats),
                   "--threads", str(a.threads)] + (["--stream-only"] if a.stream_only else [])
            out = subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True,
                                 text=True).stdout
            d = json.loads(out)
            runs[name].append({k: d[k] for k in KEYS})
            print(f"round {r + 1}/{a.rounds} {name}: streaming per frame "
                  f"{d['stream_per_frame_ms']:.1f} ms", file=sys.stderr)

    def median(v: list[dict], k: str) -> float:
        xs = [x[k] for x in v if x[k] is not None]
        return statistics.median(xs) if xs else float("nan")

    med = {n: {k: median(v, k) for k in KEYS} for n, v in runs.items()}
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical cores); {a.frames} frames, "
          f"{a.queries} queries, {a.threads} threads, medians of {a.rounds} rounds")
    tract = med.get("fp32, tract's f32 kernels")
    extra = " speed-up over tract's f32 (video, streaming) |" if tract else ""
    print("| variant | load s | encoder ms | decoder ms | per target frame ms (video) | "
          "per target frame ms (streaming) | video ms | speed-up over fp32 (video, streaming) |"
          + extra)
    print("|---|---|---|---|---|---|---|---|" + ("---|" if tract else ""))
    base = med["fp32"]
    for n, m in med.items():
        row = (f"| {n} | {m['load_s']:.2f} | {m['encode_ms']:.1f} | {m['decode_ms']:.1f} | "
               f"{m['per_frame_ms']:.1f} | {m['stream_per_frame_ms']:.1f} | {m['video_ms']:.0f} | "
               f"{base['video_ms'] / m['video_ms']:.2f}x, "
               f"{base['stream_per_frame_ms'] / m['stream_per_frame_ms']:.2f}x |")
        if tract:
            row += (f" {tract['video_ms'] / m['video_ms']:.2f}x, "
                    f"{tract['stream_per_frame_ms'] / m['stream_per_frame_ms']:.2f}x |")
        print(row)
    if a.json:
        Path(a.json).write_text(json.dumps({"cpu": cpu_name(), "medians": med, "runs": runs},
                                           indent=1))


if __name__ == "__main__":
    main()
