"""Fetches the photographic wallpapers of a fixed list of Debian packages into a folder of RGB
PNGs, for `pointst3r synth --textures DIR` (training textures; nothing here is committed).

    python models/tools/wallpapers.py --out data/wallpapers [--max-side 1024]

Each package is downloaded with `apt-get download` (the Debian mirror is the only source) and
unpacked with `dpkg -x` into a temporary folder; every JPEG / PNG / WebP image under
/usr/share/{backgrounds,wallpapers} of at least 256 px on its short side is converted to RGB,
one per wallpaper (the largest of a multi-size folder),
scaled down so its long side is at most --max-side (Pillow LANCZOS; the synth renderer crops
and mip-maps them, a 4K original only costs load time) and written as
`<package>__<name>.png`. Existing files are kept (the script can be re-run to resume).

`mate-backgrounds` is reserved for independent evaluation and is refused, whatever the list.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

PACKAGES = [
    "gnome-backgrounds",
    "ukui-wallpapers",
    "plasma-workspace-wallpapers",
    "sway-backgrounds",
    "lomiri-wallpapers",
    "lomiri-wallpapers-16.04",
    "lomiri-wallpapers-20.04",
]
RESERVED = {"mate-backgrounds"}
EXTS = {".jpg", ".jpeg", ".png", ".webp"}
ROOTS = ("usr/share/backgrounds", "usr/share/wallpapers")


def fetch(pkg: str, work: Path) -> Path:
    if pkg in RESERVED:
        raise SystemExit(f"error: {pkg} is reserved for independent evaluation and must not be used")
    dl = work / "deb"
    dl.mkdir(exist_ok=True)
    r = subprocess.run(["apt-get", "download", pkg], cwd=dl, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"error: apt-get download {pkg} failed: {r.stderr.strip()}")
    deb = sorted(dl.glob(f"{pkg}_*.deb"))
    if not deb:
        raise SystemExit(f"error: apt-get download {pkg} wrote no .deb")
    dest = work / pkg
    subprocess.run(["dpkg", "-x", str(deb[-1]), str(dest)], check=True)
    return dest


SIZE_NAME = re.compile(r"^(\d+)x(\d+)$")


def pick_images(root: Path) -> dict:
    """-> {output name: source file}. KDE-style wallpapers ship one picture at many sizes
    (`<Name>/contents/images/1920x1080.jpg`, `.../3840x2160.png`, ...): only the largest of
    each folder is kept, so one wallpaper counts once."""
    best: dict = {}
    for sub in ROOTS:
        base = root / sub
        if not base.is_dir():
            continue
        for f in sorted(base.rglob("*")):
            if f.suffix.lower() not in EXTS or not f.is_file():
                continue
            rel = f.relative_to(base).with_suffix("")
            m = SIZE_NAME.match(rel.name)
            if m:
                key, area = "_".join(rel.parent.parts), int(m.group(1)) * int(m.group(2))
            else:
                key, area = "_".join(rel.parts), 0
            key = key.replace(" ", "_")
            if key not in best or area > best[key][0]:
                best[key] = (area, f)
    return {k: f for k, (_, f) in best.items()}


def convert(src: Path, dst: Path, max_side: int) -> bool:
    try:
        with Image.open(src) as im:
            im = im.convert("RGB")
            w, h = im.size
            if min(w, h) < 256:
                return False
            s = max_side / max(w, h)
            if s < 1:
                im = im.resize((max(1, round(w * s)), max(1, round(h * s))), Image.Resampling.LANCZOS)
            tmp = dst.with_suffix(".tmp.png")
            im.save(tmp)
            os.replace(tmp, dst)
            return True
    except (OSError, ValueError) as e:
        print(f"skipped {src}: {e}", file=sys.stderr)
        return False


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--max-side", type=int, default=1024)
    ap.add_argument("--packages", default=",".join(PACKAGES), help="comma-separated Debian packages")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    pkgs = [p for p in a.packages.split(",") if p]
    for p in pkgs:
        if p in RESERVED:
            raise SystemExit(f"error: {p} is reserved for independent evaluation and must not be used")
    total = 0
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        for pkg in pkgs:
            root = fetch(pkg, work)
            n = 0
            for name, f in sorted(pick_images(root).items()):
                dst = out / f"{pkg}__{name}.png"
                if dst.exists() or convert(f, dst, a.max_side):
                    n += 1
            print(f"{pkg}: {n} images")
            total += n
    print(f"{total} images in {out}")


if __name__ == "__main__":
    main()
