#!/usr/bin/env bash
# The project's test command (README "Tests"). Installs the small Python environment the
# interop tests need (numpy: they check that numpy reads the files we write), runs the whole
# Rust suite (the C library's tests build and run its C example with the system `cc`), then
# builds and installs the Python package (maturin, from PyPI) and runs its pytest suite.
# Needs no torch and no network beyond PyPI and crates.io on the first run.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv-test
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import numpy, PIL, pytest, distributed" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/requirements.txt \
    -r python/requirements-test.txt
fi
export POINTST3R_TEST_PYTHON="$PWD/$venv/bin/python"
# The single-file build (the int8 bundle compiled in) for tests/deploy.rs; built first, since
# the test build then relinks target/debug/pointst3r without the feature.
cargo build --quiet --features embed-model --bin pointst3r
mkdir -p target/embedded && cp target/debug/pointst3r target/embedded/pointst3r
export POINTST3R_EMBEDDED_EXE="$PWD/target/embedded/pointst3r"
cargo test --workspace --all-targets "$@"
cli="$PWD/target/debug/pointst3r"
if [ "${POINTST3R_FREE_DISK:-0}" = 1 ]; then
  # Low-disk machines (CI sets this): keep the CLI the Python tests drive, drop the rest of
  # the debug build (its ~30 test binaries) before the wheel's release build.
  mkdir -p target/ci && cp "$cli" target/ci/pointst3r && cli="$PWD/target/ci/pointst3r"
  rm -rf target/debug
  df -h . | tail -1
fi
# The Python package as a user gets it: the distributable wheel (scripts/wheel.sh: a release
# build carrying the bundles and the executable), installed here and, by
# python/tests/test_wheel.py, into a fresh environment outside the clone.
wheel="$(PYTHON="$PWD/$venv/bin/python" ./scripts/wheel.sh target/wheels | tail -1)"
"$venv/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps "$wheel"
POINTST3R_WHEEL="$PWD/$wheel" POINTST3R_CLI="$cli" \
  "$venv/bin/python" -m pytest -q python/tests
