"""Training throughput of the PointSt3R `small` model on this CPU: pairs per second for each
lever of the CPU recipe, measured in one run on the same data (median of the timed steps after
warm-up steps).

    models/.venv/bin/python benches/train_throughput.py --data data/train48 [--steps 6 --warmup 2]

Levers, each row adding one to the row above (the first row is the recipe of the model
committed before 2026-12-16):
  baseline       256x192, DPT heads every step, fp32, 1 torch thread, batch 4
  +threads2      2 torch threads
  +no-dpt        DPT pointmap heads skipped (matching + visibility only)
  +crop128x96    128x96 windows at the model's scale (48 tokens instead of 192)
  +packed        frames / depth / object ids memory-mapped from a packed copy (no PNG or npz decoding)
  +prefetch      the next batch built in a background thread
  +bf16          bfloat16 autocast (oneDNN; AMX / AVX512-BF16 where the CPU has them)
  +batch8        batch 8 (pairs per second, not steps)
Prints the CPU model, a table of ms/step, pairs/s and the ratio to the baseline.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pointst3r_net.config import get_config  # noqa: E402
from pointst3r_net.data import SynthDataset  # noqa: E402
from pointst3r_net.losses import LossConfig, total_loss  # noqa: E402
from pointst3r_net.model import build_model  # noqa: E402
from pointst3r_net.train import Prefetcher, make_batch  # noqa: E402

LEVERS = [
    ("baseline", dict(threads=1, dpt=True, crop=None, bf16=False, prefetch=False, batch=4, packed=False)),
    ("+threads2", dict(threads=2)),
    ("+no-dpt", dict(dpt=False)),
    ("+crop128x96", dict(crop=(128, 96))),
    ("+packed", dict(packed=True)),
    ("+prefetch", dict(prefetch=True)),
    ("+bf16", dict(bf16=True)),
    ("+batch8", dict(batch=8)),
]


def cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return subprocess.run(["uname", "-m"], capture_output=True, text=True).stdout.strip()


def run(ds, cfg, o, steps, warmup, strides):
    torch.set_num_threads(o["threads"])
    torch.manual_seed(0)
    net = build_model(cfg)
    net.train()
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=1e-4)
    lcfg = LossConfig(npos=1024, dyn_ratio=0.5, temperature=0.1, w_static=1, w_dynamic=1, match_conf=False)
    n = warmup + steps

    def build(s):
        rng = np.random.default_rng([0, s])
        return rng, make_batch(ds, rng, cfg, o["batch"], strides, augment=True, crop=o["crop"],
                               stride_weights="uniform")

    pre = Prefetcher(build, 0, n) if o["prefetch"] else None
    times = []
    for s in range(n):
        t0 = time.perf_counter()
        rng, batch = pre.get(s) if pre else build(s)
        if o["bf16"]:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                pred = net(batch["img1"], batch["img2"], pointmap=o["dpt"])
            pred = {k: v.float() for k, v in pred.items()}
        else:
            pred = net(batch["img1"], batch["img2"], pointmap=o["dpt"])
        loss, _ = total_loss(pred, batch, lcfg, rng)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    if pre:
        pre.close()
    return statistics.median(times[warmup:])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--packed", help="packed copy of --data (python -m pointst3r_net pack), used from +packed on")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated lever names to run (default all)")
    a = ap.parse_args(argv)
    ds = SynthDataset(a.data)
    dsp = SynthDataset(a.data, packed=a.packed) if a.packed else None
    cfg = get_config("small")
    strides = list(range(1, ds.frames))
    print(f"CPU: {cpu_name()}; torch {torch.__version__}; {a.steps} timed steps after {a.warmup} warm-up")
    print("| lever (cumulative) | ms/step | batch | pairs/s | x baseline |")
    print("|---|---|---|---|---|")
    o, base = {}, None
    only = set(x for x in a.only.split(",") if x)
    for name, delta in LEVERS:
        o.update(delta)
        if only and name not in only:
            continue
        t = run(dsp if (o.get("packed") and dsp) else ds, cfg, o, a.steps, a.warmup, strides)
        pps = o["batch"] / t
        base = base or pps
        print(f"| {name} | {t * 1000:.0f} | {o['batch']} | {pps:.2f} | {pps / base:.2f} |", flush=True)


if __name__ == "__main__":
    main()
