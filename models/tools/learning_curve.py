"""Learning curve of a training run: every weights snapshot (`train --snapshot-every N` writes
RUN_DIR/snap_<step>.pth) is exported to a bundle and scored by the Rust runtime
(`pointst3r eval`) on a fixed val subset; the points go to CURVE_DIR/curve.jsonl and
CURVE_DIR/curve.png (delta_avg all / dynamic / static and AJ against training pairs, with the
CPU hours on the top axis).

    python models/tools/learning_curve.py --run runs/X --val data/val2 --out runs/X/curve [--watch]

--glob 'ema_*.pth' scores the weight averages `train --ema` writes beside the snapshots instead.
--watch keeps polling for new snapshots until RUN_DIR/last.pth holds the run's final step.
Snapshots already on the curve are skipped, so the script can be stopped and restarted.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def metric(d: dict, name: str):
    v = d.get(name)
    return None if v is None else 100.0 * float(v)


def score(snap: Path, val: Path, work: Path, binary: Path, threads: int, python: str) -> dict:
    bundle = work / "bundle"
    shutil.rmtree(bundle, ignore_errors=True)
    subprocess.run([python, "-m", "pointst3r_net", "export", "--config", "small", "--checkpoint", str(snap),
                    "--out", str(bundle), "--name", f"curve-{snap.stem}"], cwd=ROOT / "models", check=True,
                   stdout=subprocess.DEVNULL)
    js = work / f"{snap.stem}.json"
    if js.exists():
        js.unlink()
    t0 = time.time()
    # The argmax, pinned: curves stay comparable with every earlier one (eval's default is Viterbi).
    subprocess.run([str(binary), "eval", "--dataset", str(val), "--model", str(bundle), "--threads", str(threads),
                    "--decode", "argmax", "--json", str(js)], check=True, stdout=subprocess.DEVNULL)
    r = json.loads(js.read_text())
    shutil.rmtree(bundle, ignore_errors=True)
    out = {"eval_seconds": round(time.time() - t0, 1)}
    for part in ("mean", "dynamic", "static"):
        d = r.get(part) or {}
        out[f"{part}_delta_avg"] = metric(d, "average_pts_within_thresh")
        out[f"{part}_aj"] = metric(d, "average_jaccard")
        out[f"{part}_oa"] = metric(d, "occlusion_accuracy")
        for px in (1, 2):
            out[f"{part}_within_{px}"] = metric(d, f"pts_within_{px}")
    return out


def plot(points, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not points:
        return
    points = sorted(points, key=lambda p: p["pairs"])
    x = [p["pairs"] for p in points]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key, label in (("mean_delta_avg", "delta_avg (all)"), ("dynamic_delta_avg", "delta_avg (dynamic)"),
                       ("static_delta_avg", "delta_avg (static)"), ("mean_aj", "AJ (all)")):
        ax.plot(x, [p.get(key) for p in points], marker="o", label=label)
    ax.set_xlabel("training pairs")
    ax.set_ylabel("x100")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    if all(p.get("hours") for p in points):
        sec = ax.secondary_xaxis("top", functions=(lambda v: v * points[-1]["hours"] / max(1, x[-1]),
                                                   lambda h: h * max(1, x[-1]) / points[-1]["hours"]))
        sec.set_xlabel("training hours (wall, 2 cores)")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--val", required=True, help="pointst3r-synth dataset (a fixed val subset)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--binary", default=str(ROOT / "target" / "release" / "pointst3r"))
    ap.add_argument("--glob", default="snap_*.pth", help="which weights of RUN_DIR to score (ema_*.pth: train --ema)")
    ap.add_argument("--watch", action="store_true")
    ap.add_argument("--poll", type=float, default=30.0)
    a = ap.parse_args(argv)
    run, out = Path(a.run), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    curve = out / "curve.jsonl"
    python = sys.executable
    import torch

    while True:
        done = {}
        if curve.exists():
            for line in curve.read_text().splitlines():
                if line.strip():
                    p = json.loads(line)
                    done[p["snapshot"]] = p
        for snap in sorted(run.glob(a.glob)):
            if snap.name in done:
                continue
            meta = torch.load(snap, map_location="cpu", weights_only=True)
            p = {"snapshot": snap.name, "step": int(meta["step"]), "pairs": int(meta["pairs"]),
                 "hours": round(float(meta["time"]) / 3600, 3)}
            p.update(score(snap, Path(a.val), out, Path(a.binary), a.threads, python))
            with open(curve, "a") as f:
                f.write(json.dumps(p) + "\n")
            done[snap.name] = p
            print(json.dumps(p), flush=True)
            plot(list(done.values()), out / "curve.png", f"learning curve: {run.name} on {Path(a.val).name}")
        if not a.watch:
            break
        last = run / "last.pth"
        if last.exists():
            ck = torch.load(last, map_location="cpu", weights_only=False)
            if int(ck["step"]) >= int(ck["train_args"]["steps"]) and all(
                    s.name in done for s in run.glob(a.glob)):
                break
        time.sleep(a.poll)
    plot(list(done.values()), out / "curve.png", f"learning curve: {run.name} on {Path(a.val).name}")


if __name__ == "__main__":
    main()
