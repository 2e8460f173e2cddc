"""Learning curves of several runs side by side (the curve.jsonl files `learning_curve.py`
writes), against the training pairs each run added, with an optional starting point (the
bundle the runs were initialised from, scored by `pointst3r eval --json`).

    python models/tools/compare_curves.py --out curves.png --start runs/start.json \
        dense=runs/dense/curve/curve.jsonl distilled=runs/distill/curve/curve.jsonl

Two panels: delta_avg (all tracks, solid; dynamic, dashed) and the share of points within
1 px and 2 px (at 256x256), x100. A markdown table of every point goes to stdout.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def load(path: Path) -> list[dict]:
    pts = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return sorted(pts, key=lambda p: p["pairs"])


def start_point(path: Path) -> dict:
    r = json.loads(path.read_text())
    p = {"pairs": 0, "step": 0, "hours": 0.0, "snapshot": path.name}
    for part in ("mean", "dynamic", "static"):
        d = r.get(part) or {}
        for key, name in (("delta_avg", "average_pts_within_thresh"), ("aj", "average_jaccard"),
                          ("oa", "occlusion_accuracy"), ("within_1", "pts_within_1"), ("within_2", "pts_within_2")):
            v = d.get(name)
            p[f"{part}_{key}"] = None if v is None else 100.0 * float(v)
    return p


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="LABEL=CURVE_JSONL")
    ap.add_argument("--start", help="eval --json of the initial bundle (pairs 0 of every run)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default="learning curves")
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = start_point(Path(a.start)) if a.start else None
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    print("| run | step | pairs | hours | delta_avg | dyn | static | AJ | OA | < 1 px | < 2 px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    if start:
        print(f"| start | 0 | 0 | 0 | {start['mean_delta_avg']:.2f} | {start['dynamic_delta_avg']:.2f} | "
              f"{start['static_delta_avg']:.2f} | {start['mean_aj']:.2f} | {start['mean_oa']:.2f} | "
              f"{start['mean_within_1']:.2f} | {start['mean_within_2']:.2f} |")
    for k, spec in enumerate(a.runs):
        label, _, path = spec.partition("=")
        pts = load(Path(path))
        if start:
            pts = [start] + pts
        x = [p["pairs"] for p in pts]
        c = f"C{k}"
        ax1.plot(x, [p["mean_delta_avg"] for p in pts], marker="o", color=c, label=f"{label}: all")
        ax1.plot(x, [p["dynamic_delta_avg"] for p in pts], marker="o", color=c, ls="--", label=f"{label}: dynamic")
        ax2.plot(x, [p.get("mean_within_1") for p in pts], marker="o", color=c, label=f"{label}: < 1 px")
        ax2.plot(x, [p.get("mean_within_2") for p in pts], marker="s", color=c, ls="--", label=f"{label}: < 2 px")
        for p in pts[1 if start else 0:]:
            print(f"| {label} | {p['step']} | {p['pairs']} | {p['hours']} | {p['mean_delta_avg']:.2f} | "
                  f"{p['dynamic_delta_avg']:.2f} | {p['static_delta_avg']:.2f} | {p['mean_aj']:.2f} | "
                  f"{p['mean_oa']:.2f} | {p.get('mean_within_1', float('nan')):.2f} | "
                  f"{p.get('mean_within_2', float('nan')):.2f} |")
    for ax, yl in ((ax1, "delta_avg x100"), (ax2, "points within (x100)")):
        ax.set_xlabel("training pairs added")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(a.title)
    fig.tight_layout()
    out = Path(a.out)
    tmp = out.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
