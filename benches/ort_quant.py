#!/usr/bin/env python3
"""The peer for the int8 bundles: onnxruntime's own `quantize_dynamic` of the same fp32 bundle.

1. Writes that quantisation as a model bundle (`--out`, default out/ort-int8): encoder and
   decoder through `onnxruntime.quantization.quantize_dynamic` (int8 weights per channel,
   MatMul only, the tool's defaults otherwise: uint8 activations with a dynamic zero point),
   the pointmap graph copied, model.json with the new checksums. `pointst3r report` then runs
   it under tract like any bundle (accuracy, fidelity, latency).
2. Times, per target frame in the encode-once schedule (benches/ort_compare.py, same frames,
   same queries), the fp32 bundle, our int8 bundle and onnxruntime's int8 bundle, each under
   tract (ours) and under onnxruntime, and prints the table with the ratios.

    models/.venv/bin/python benches/ort_quant.py --model models/pointst3r-small \\
        --int8 models/pointst3r-small-int8 --threads 1
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def sha256(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def ort_bundle(src: Path, out: Path) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    m = json.loads((src / "model.json").read_text())
    if m.get("precision") != "fp32":
        sys.exit(f"{src}: precision {m.get('precision')}, expected an fp32 bundle")
    out.mkdir(parents=True)
    files = {}
    for name, g in m["graphs"].items():
        dst = out / g["file"]
        if name in ("encoder", "decoder"):
            quantize_dynamic(str(src / g["file"]), str(dst), weight_type=QuantType.QInt8,
                             per_channel=True, op_types_to_quantize=["MatMul"],
                             use_external_data_format=True)
        else:
            shutil.copy(src / g["file"], dst)
            if g.get("data"):
                shutil.copy(src / g["data"], out / g["data"])
    for f in sorted(out.iterdir()):
        files[f.name] = {"sha256": sha256(f), "bytes": f.stat().st_size}
    for name, g in m["graphs"].items():
        data = [f for f in files if f.startswith(g["file"]) and f != g["file"]]
        g["data"] = data[0] if data else None
    m["name"] = m["name"].removesuffix("-fp32") + "-ort-quantize-dynamic"
    m["precision"] = "int8"
    m["files"] = files
    m["quantization"] = {"from": str(src), "tool": "onnxruntime.quantization.quantize_dynamic "
                         "(QInt8 weights, per_channel, MatMul; QUInt8 dynamic activations)"}
    (out / "model.json").write_text(json.dumps(m, indent=2) + "\n")
    print(f"wrote {out} ({sum(v['bytes'] for v in files.values()) / 1e6:.1f} MB)", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="models/pointst3r-small", help="the fp32 bundle")
    ap.add_argument("--int8", default="models/pointst3r-small-int8", help="our int8 bundle")
    ap.add_argument("--out", default="out/ort-int8", help="onnxruntime's int8 bundle (written if missing)")
    ap.add_argument("--threads", type=int, default=1, choices=[1, 2])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--queries", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="write the numbers to this file")
    a = ap.parse_args()
    out = ROOT / a.out
    if not (out / "model.json").is_file():
        ort_bundle(ROOT / a.model, out)
    subprocess.run(["cargo", "build", "--release", "--example", "bench_frames"], cwd=ROOT, check=True)
    rows = []
    for label, bundle in [("fp32", a.model), ("ours int8", a.int8), ("onnxruntime int8", a.out)]:
        js = ROOT / "out" / f"ort_quant_{label.replace(' ', '_')}.json"
        cmd = [sys.executable, str(ROOT / "benches" / "ort_compare.py"), "--model", str(ROOT / bundle),
               "--threads", str(a.threads), "--frames", str(a.frames), "--queries", str(a.queries),
               "--repeats", str(a.repeats), "--no-build", "--no-naive", "--json", str(js)]
        print(f"== {label}: {' '.join(cmd)}", file=sys.stderr)
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=sys.stderr)
        r = json.loads(js.read_text())
        rows.append((label, bundle, r))
    cpu = rows[0][2]["cpu"]
    print(f"CPU: {cpu}; {a.frames - 1} target frames, {a.queries} queries, threads {a.threads}; "
          f"ms per target frame, encode-once schedule (benches/ort_compare.py)\n")
    print("| graphs | under tract (pointst3r) | under onnxruntime | tract / onnxruntime | tracks identical |")
    print("|---|---|---|---|---|")
    base = rows[0][2]["ours"]["per_frame_ms"]
    for label, bundle, r in rows:
        o, t = r["ours"]["per_frame_ms"], r["onnxruntime"]["per_frame_ms"]
        print(f"| {label} (`{bundle}`) | {o:.1f} ({base / o:.2f}x fp32) | {t:.1f} | {o / t:.2f} | "
              f"{100 * r['track_agreement']:.1f} % |")
    if a.json:
        Path(a.json).write_text(json.dumps({"cpu": cpu, "threads": a.threads, "rows": [
            {"label": l, "bundle": b, "tract_ms": r["ours"]["per_frame_ms"],
             "onnxruntime_ms": r["onnxruntime"]["per_frame_ms"], "track_agreement": r["track_agreement"]}
            for l, b, r in rows]}, indent=2))


if __name__ == "__main__":
    main()
