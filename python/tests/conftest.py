"""Shared fixtures: the repository, the bundled clip, the command-line tool."""

import os
import pathlib
import subprocess

import numpy as np
import pytest
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[2]
CLIP = ROOT / "assets" / "clip"
DAVIS = ROOT / "tests" / "fixtures" / "np2" / "tapvid" / "davis_p5.pkl"


def cli() -> pathlib.Path:
    """The `pointst3r` binary: $POINTST3R_CLI, else target/release, else target/debug."""
    env = os.environ.get("POINTST3R_CLI")
    if env:
        return pathlib.Path(env)
    for profile in ("release", "debug"):
        p = ROOT / "target" / profile / "pointst3r"
        if p.is_file():
            return p
    pytest.fail("no pointst3r binary: run `cargo build --release --bin pointst3r` first")


def run_cli(*args) -> subprocess.CompletedProcess:
    r = subprocess.run([str(cli()), *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="session")
def clip_frames():
    """The first 6 frames of the bundled clip, decoded by Pillow (which the library's JPEG
    decoder matches byte for byte), and their file names."""
    names = sorted(p.name for p in CLIP.glob("*.jpg"))[:6]
    video = np.stack([np.asarray(Image.open(CLIP / n).convert("RGB")) for n in names])
    return video, names


@pytest.fixture(scope="session")
def clip_queries():
    rows = [
        line.split(",")
        for line in (CLIP / "queries.csv").read_text().splitlines()
        if line and not line.startswith("#") and not line.startswith("t,")
    ]
    return np.array(rows, dtype=np.float32)


@pytest.fixture(scope="session")
def tracker():
    import pointst3r

    return pointst3r.Tracker(threads=2)
