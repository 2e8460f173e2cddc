"""The distributable wheel (scripts/wheel.sh; scripts/test.sh builds it and names it in
$POINTST3R_WHEEL): installed into a fresh virtual environment outside the clone and used from
another folder with no $POINTST3R_MODEL, `pointst3r.Tracker()` finds the bundles the wheel
carries and tracks the clip as the source tree's command does; the `pointst3r` console command
runs the executable the wheel carries, which finds the same bundles."""

import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import CLIP, run_cli

WHEEL = os.environ.get("POINTST3R_WHEEL")

pytestmark = pytest.mark.skipif(
    not WHEEL, reason="$POINTST3R_WHEEL names no wheel (scripts/test.sh builds one and sets it)"
)


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    d = tmp_path_factory.mktemp("wheel")
    env_dir = d / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True)
    subprocess.run([str(env_dir / "bin" / "pip"), "install", "--quiet",
                    "--disable-pip-version-check", WHEEL], check=True)
    work = d / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("POINTST3R_MODEL", "POINTST3R_CLI", "PYTHONPATH", "VIRTUAL_ENV")}
    env["HOME"] = str(d / "home")
    env["POINTST3R_INT8_KERNEL"] = "ours"
    return env_dir, work, env


def frames_dir(tmp_path) -> pathlib.Path:
    frames = tmp_path / "frames"
    frames.mkdir()
    for n in sorted(p.name for p in CLIP.glob("*.jpg"))[:6]:
        shutil.copy(CLIP / n, frames / n)
    return frames


def test_installed_wheel_tracks_as_the_cli(tmp_path, venv):
    env_dir, work, env = venv
    frames = frames_dir(tmp_path)
    out = tmp_path / "wheel.npz"
    script = f"""
import numpy as np, pointst3r
print(pointst3r.__file__)
print(pointst3r.default_model())
video = pointst3r.read_frames({str(frames)!r})
rows = [l.split(",") for l in open({str(CLIP / "queries.csv")!r}).read().splitlines()
        if l and not l.startswith("#") and not l.startswith("t,")]
q = np.array(rows, dtype=np.float32)
tracks, visible, scores = pointst3r.Tracker(threads=2).track(video, q)
np.savez({str(out)!r}, tracks=tracks, visible=visible, scores=scores)
"""
    r = subprocess.run([str(env_dir / "bin" / "python"), "-c", script], cwd=work, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    module, model = r.stdout.splitlines()[:2]
    site = str(env_dir)
    assert module.startswith(site), module
    assert model.startswith(site) and model.endswith("share/pointst3r/models/pointst3r-small"), model
    cli_out = tmp_path / "cli.npz"
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--decode", "argmax", "--out", cli_out)
    a, b = np.load(out), np.load(cli_out)
    for k in ("tracks", "visible", "scores"):
        np.testing.assert_array_equal(a[k], b[k])


def test_console_command_runs_the_carried_executable(tmp_path, venv):
    env_dir, work, env = venv
    exe = env_dir / "bin" / "pointst3r"
    r = subprocess.run([str(exe), "--help"], cwd=work, env=env, capture_output=True, text=True)
    assert r.returncode == 0 and "Track any point" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([str(exe), "info", "--precision", "int8"], cwd=work, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{env_dir}" in r.stdout and "pointst3r-small-int8" in r.stdout, r.stdout
    frames = frames_dir(tmp_path)
    a, b = tmp_path / "entry.csv", tmp_path / "cli.csv"
    r = subprocess.run([str(exe), "track", "--threads", "2", "--frames", str(frames), "--queries",
                        str(CLIP / "queries.csv"), "--out", str(a)], cwd=work, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    run_cli("track", "--threads", "2", "--frames", frames, "--queries", CLIP / "queries.csv",
            "--out", b)
    assert a.read_text() == b.read_text()
