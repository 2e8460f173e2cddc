#!/usr/bin/env bash
# The project's test command (README "Tests"). Installs the small Python environment the
# interop tests need (numpy: they check that numpy reads the files we write), then runs the
# whole Rust suite. Needs no torch and no network beyond PyPI on the first run.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv-test
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import numpy" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/requirements.txt
fi
export POINTST3R_TEST_PYTHON="$PWD/$venv/bin/python"
cargo test --workspace --all-targets "$@"
