#!/usr/bin/env bash
# Builds the distributable wheel (issue 27): the Python package with the default bundles as
# package data and the `pointst3r` executable inside it, so that
# `pip install pointst3r-*.whl` into any virtual environment gives a working
# `pointst3r.Tracker()` and the `pointst3r` command, with no Rust toolchain and no clone.
#
#   scripts/wheel.sh [OUT_DIR]        (default target/wheels; prints the wheel's path last)
#
# The package is laid out as an installation prefix: `pointst3r/bin/pointst3r` and
# `pointst3r/share/pointst3r/models/<bundle>`, where both the executable (its
# `<exe>/../share/pointst3r/models` rule) and the extension (the package's own data) look.
# $POINTST3R_WHEEL_BUNDLES picks the bundles (default: all three committed ones). The wheel is
# built by the pinned backend in pyproject.toml (`pip wheel`), as `pip install ./python` builds.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-target/wheels}"
python="${PYTHON:-python3}"
bundles="${POINTST3R_WHEEL_BUNDLES:-pointst3r-small pointst3r-small-fp16 pointst3r-small-int8}"
pkg=python/pointst3r
stage=("$pkg/bin" "$pkg/share")
for p in "${stage[@]}"; do
  if [ -e "$p" ]; then
    echo "wheel.sh: $p exists (left by an interrupted run?); remove it first" >&2
    exit 1
  fi
done
tmp="$(mktemp -d)"
trap 'rm -rf "${stage[@]}" "$tmp"' EXIT
cargo build --release --quiet --bin pointst3r
mkdir -p "$pkg/bin" "$pkg/share/pointst3r/models"
# Line tables are for debugging here; the copy in the wheel is stripped (29 MB, not 185).
strip -o "$pkg/bin/pointst3r" target/release/pointst3r
for b in $bundles; do
  cp -r "models/$b" "$pkg/share/pointst3r/models/$b"
  rm -f "$pkg/share/pointst3r/models/$b/README.md"
done
mkdir -p "$out"
# manylinux_2_28 (glibc 2.28, 2018: Debian 10, Ubuntu 18.10, RHEL 8 and later): maturin checks
# the extension's symbol versions against it (its auditwheel check) and strips it; the
# executable is checked below.
tag=manylinux_2_28
MATURIN_PEP517_ARGS="--compatibility $tag --strip" \
  "$python" -m pip wheel --quiet --disable-pip-version-check --no-deps -w "$tmp" ./python
built="$(ls "$tmp"/pointst3r-*.whl)"
wheel="$out/$(basename "$built")"
mv -f "$built" "$wheel"
need="$(objdump -T "$pkg/bin/pointst3r" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)"
if [ "$(printf '%s\nGLIBC_2.28\n' "$need" | sort -V | tail -1)" != GLIBC_2.28 ]; then
  echo "wheel.sh: bin/pointst3r needs $need, newer than $tag allows" >&2
  exit 1
fi
"$python" - "$wheel" "$need" <<'PY'
import sys, zipfile
w = sys.argv[1]
z = zipfile.ZipFile(w)
names = z.namelist()
exe = [i for i in z.infolist() if i.filename == "pointst3r/bin/pointst3r"]
assert exe, f"{w}: no pointst3r/bin/pointst3r"
assert (exe[0].external_attr >> 16) & 0o111, f"{w}: pointst3r/bin/pointst3r is not executable"
models = sorted({n.split("/")[4] for n in names if n.startswith("pointst3r/share/pointst3r/models/")})
size = sum(i.compress_size for i in z.infolist())
print(f"{w}: {size / 1e6:.0f} MB, bundles {', '.join(models)}, executable "
      f"{exe[0].file_size / 1e6:.0f} MB (needs {sys.argv[2]})", file=sys.stderr)
PY
echo "$wheel"
