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
# shellcheck source=scripts/lib.sh
. scripts/lib.sh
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
# Line tables are for debugging here; the copy in the wheel is stripped (30 MB, not 192).
strip -o "$pkg/bin/pointst3r" target/release/pointst3r
for b in $bundles; do
  copy_bundle "models/$b" "$pkg/share/pointst3r/models/$b"
done
mkdir -p "$out"
# The manylinux tag is the newest glibc symbol version the executable needs (the extension is
# built from the same code and libraries; maturin checks it against the tag, its auditwheel
# check, and fails if it needs more). For an older tag, build on an older system.
need="$(objdump -T "$pkg/bin/pointst3r" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)"
tag="manylinux_$(echo "${need#GLIBC_}" | tr . _)"
MATURIN_PEP517_ARGS="--compatibility $tag --strip" \
  "$python" -m pip wheel --quiet --disable-pip-version-check --no-deps -w "$tmp" ./python
built="$(ls "$tmp"/pointst3r-*.whl)"
wheel="$out/$(basename "$built")"
mv -f "$built" "$wheel"
"$python" - "$wheel" "$need" "$tag" <<'PY'
import sys, zipfile
w = sys.argv[1]
z = zipfile.ZipFile(w)
names = z.namelist()
exe = [i for i in z.infolist() if i.filename == "pointst3r/bin/pointst3r"]
assert sys.argv[3] in w, f"{w}: not tagged {sys.argv[3]}"
assert exe, f"{w}: no pointst3r/bin/pointst3r"
assert (exe[0].external_attr >> 16) & 0o111, f"{w}: pointst3r/bin/pointst3r is not executable"
models = sorted({n.split("/")[4] for n in names if n.startswith("pointst3r/share/pointst3r/models/")})
size = sum(i.compress_size for i in z.infolist())
import re, subprocess, tempfile
ext = [n for n in names if re.match(r"pointst3r/_native.*\.so$", n)]
assert ext, f"{w}: no extension module"
with tempfile.NamedTemporaryFile(suffix=".so") as f:
    f.write(z.read(ext[0]))
    f.flush()
    syms = subprocess.run(["objdump", "-T", f.name], capture_output=True, text=True).stdout
ext_need = max(re.findall(r"GLIBC_([0-9.]+)", syms), key=lambda v: tuple(map(int, v.split("."))))
print(f"{w}: {size / 1e6:.0f} MB, bundles {', '.join(models)}, executable "
      f"{exe[0].file_size / 1e6:.0f} MB (needs {sys.argv[2]}), extension needs GLIBC_{ext_need}",
      file=sys.stderr)
PY
echo "$wheel"
