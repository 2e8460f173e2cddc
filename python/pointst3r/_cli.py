"""The `pointst3r` console command of a wheel: runs the executable the wheel carries
(`pointst3r/bin/pointst3r`, scripts/wheel.sh), which finds the wheel's bundles beside it."""

from __future__ import annotations

import os
import subprocess
import sys


def executable() -> str:
    return os.path.join(os.path.dirname(os.path.abspath(__file__)), "bin", "pointst3r")


def main() -> None:
    exe = executable()
    if not os.path.isfile(exe):
        sys.exit(
            f"pointst3r: {exe}: missing. This installation of the Python package was built "
            "from the source tree without the executable (`pip install ./python`); the wheel "
            "scripts/wheel.sh builds carries it, or use the `pointst3r` the clone's "
            "`cargo build --release` makes."
        )
    argv = [exe, *sys.argv[1:]]
    if os.name == "posix":
        try:
            os.execv(exe, argv)
        except PermissionError:
            sys.exit(f"pointst3r: {exe}: not executable (was the wheel unpacked without file modes?)")
    sys.exit(subprocess.call(argv))


if __name__ == "__main__":
    main()
