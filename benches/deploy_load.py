"""Load time and peak RSS of the single-file build (`--features embed-model`, the int8 bundle
compiled in) against the same executable code with the bundle read from its folder (issue 27).

    python3 benches/deploy_load.py --folder-exe target/dist/pointst3r \
        --embedded-exe /path/to/embedded/pointst3r [--rounds 5]

Each round runs both, alternated, as `track` on the first 4 frames of the bundled clip (4 x 4
grid, one thread), from an empty folder with no $HOME (so no verification record: both hash
the whole bundle) and the int8 kernels forced to ours (no timing at load). Prints the medians
of the tool's own "model load" time and of the process's peak RSS (wait4), and the ratios.
"""

import argparse
import os
import pathlib
import re
import shutil
import statistics
import subprocess
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--folder-exe", required=True)
    ap.add_argument("--embedded-exe", required=True)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp())
    frames = tmp / "frames"
    frames.mkdir()
    for n in sorted(p.name for p in (ROOT / "assets/clip").glob("*.jpg"))[:4]:
        shutil.copy(ROOT / "assets/clip" / n, frames / n)
    env = {k: v for k, v in os.environ.items() if k not in ("POINTST3R_MODEL", "HOME")}
    env["POINTST3R_INT8_KERNEL"] = "ours"
    env["POINTST3R_VERIFY_CACHE"] = "off"
    model = str(ROOT / "models/pointst3r-small-int8")
    res = {"folder": ([], []), "embedded": ([], [])}
    for r in range(a.rounds):
        for kind, exe, extra in (("folder", a.folder_exe, ["--model", model]),
                                 ("embedded", a.embedded_exe, [])):
            out = tmp / f"{kind}{r}.csv"
            args = ["track", "--frames", str(frames), "--grid", "4", "--threads", "1",
                    "--out", str(out), *extra]
            log = tmp / f"{kind}{r}.log"
            with open(log, "w") as f:
                p = subprocess.Popen([exe, *args], cwd=tmp, env=env, stdout=f, stderr=f)
                _, status, usage = os.wait4(p.pid, 0)
            text = log.read_text()
            if status != 0:
                raise SystemExit(f"{exe} failed: {text}")
            m = re.search(r"model load ([0-9.]+) s", text)
            res[kind][0].append(float(m.group(1)))
            res[kind][1].append(usage.ru_maxrss / 1024)  # KiB -> MiB
    sizes = {k: os.path.getsize(e) / 1e6 for k, e in (("folder", a.folder_exe),
                                                      ("embedded", a.embedded_exe))}
    print(f"{'build':<10} {'executable MB':>14} {'model load s':>13} {'peak RSS MiB':>13}")
    med = {}
    for k, (load, rss) in res.items():
        med[k] = (statistics.median(load), statistics.median(rss))
        print(f"{k:<10} {sizes[k]:>14.1f} {med[k][0]:>13.3f} {med[k][1]:>13.1f}")
    print(f"embedded / folder: load {med['embedded'][0] / med['folder'][0]:.2f}x, "
          f"peak RSS {med['embedded'][1] / med['folder'][1]:.2f}x "
          f"({a.rounds} alternated rounds, medians)")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
