"""Python binding vs command-line tool on the bundled clip, side by side in one run.

    python benches/python_vs_cli.py [--rounds 5] [--threads 2] [--frames 32]

Each round runs `pointst3r track` (release binary; its own "tracked ... in X s" line, which
excludes the model load) and `pointst3r.Tracker().track` (timed around the call only, frames
decoded beforehand), alternating, and prints medians and the ratio. Tracks are checked equal.
"""

import argparse
import pathlib
import re
import shutil
import statistics
import subprocess
import tempfile
import time

import numpy as np
from PIL import Image

import pointst3r

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLIP = ROOT / "assets" / "clip"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--cli", default=str(ROOT / "target" / "release" / "pointst3r"))
    a = ap.parse_args()
    names = sorted(p.name for p in CLIP.glob("*.jpg"))[: a.frames]
    tmp = pathlib.Path(tempfile.mkdtemp())
    (tmp / "frames").mkdir()
    for n in names:
        shutil.copy(CLIP / n, tmp / "frames" / n)
    video = np.stack([np.asarray(Image.open(CLIP / n).convert("RGB")) for n in names])
    queries = np.loadtxt(CLIP / "queries.csv", delimiter=",", comments="#", skiprows=2,
                         dtype=np.float32)
    info = subprocess.run([a.cli, "info"], capture_output=True, text=True).stdout
    cpu = next((l for l in info.splitlines() if "cpu" in l.lower()), "cpu: ?")
    t0 = time.perf_counter()
    tracker = pointst3r.Tracker(threads=a.threads)
    py_load = time.perf_counter() - t0
    cli_s, py_s, cli_load = [], [], []
    for r in range(a.rounds):
        out = tmp / f"cli{r}.npz"
        p = subprocess.run(
            [a.cli, "track", "--threads", str(a.threads), "--frames", str(tmp / "frames"),
             "--queries", str(CLIP / "queries.csv"), "--decode", "argmax", "--out", str(out)],
            capture_output=True, text=True, check=True)
        m = re.search(r"in ([0-9.]+) s .*model load ([0-9.]+) s", p.stderr)
        cli_s.append(float(m.group(1)))
        cli_load.append(float(m.group(2)))
        t0 = time.perf_counter()
        tracks, visible, scores = tracker.track(video, queries)
        py_s.append(time.perf_counter() - t0)
        cli = np.load(out)
        assert np.array_equal(cli["tracks"], tracks) and np.array_equal(cli["visible"], visible)
    mc, mp = statistics.median(cli_s), statistics.median(py_s)
    print(cpu.strip())
    print(f"{len(names)} frames x {len(queries)} queries, {a.threads} threads, {a.rounds} rounds")
    print(f"CLI track      median {mc:.3f} s  (runs {', '.join(f'{x:.3f}' for x in cli_s)})")
    print(f"Python track   median {mp:.3f} s  (runs {', '.join(f'{x:.3f}' for x in py_s)})")
    print(f"ratio Python / CLI: {mp / mc:.3f}; model load: CLI median "
          f"{statistics.median(cli_load):.2f} s, Python {py_load:.2f} s (first, cold)")


if __name__ == "__main__":
    main()
