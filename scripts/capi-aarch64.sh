#!/usr/bin/env bash
# Cross-builds the C library for aarch64 Linux, links the C example against the static library
# with the aarch64 cross compiler, and runs it under QEMU on the first 4 frames of the bundled
# clip; then compares its tracks with the native command-line tool's (when target/release or
# target/debug holds one).
# Needs: rustup target aarch64-unknown-linux-gnu, and (Debian) qemu-user gcc-aarch64-linux-gnu
# libc6-dev-arm64-cross.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/cross}"
cargo build --release -p pointst3r-capi --target aarch64-unknown-linux-gnu
lib="$CARGO_TARGET_DIR/aarch64-unknown-linux-gnu/release/libpointst3r_c.a"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
aarch64-linux-gnu-gcc -O2 -Wall -Wextra -std=c11 -D_DEFAULT_SOURCE -Icapi/include \
  capi/examples/track.c "$lib" -lgcc_s -lutil -lrt -lpthread -lm -ldl -Wl,-z,noexecstack \
  -o "$work/track"
file "$work/track" | sed "s|$work/||"
mkdir "$work/frames"
cp assets/clip/0000[0-3].jpg "$work/frames/"
start=$(date +%s.%N)
qemu-aarch64 -L /usr/aarch64-linux-gnu "$work/track" --threads 2 "$work/frames" \
  assets/clip/queries.csv "$work/aarch64.csv"
echo "aarch64 example under QEMU: $(echo "$(date +%s.%N) - $start" | bc) s"
cli=""
for c in target/release/pointst3r target/debug/pointst3r; do
  if [ -x "$c" ]; then cli="$c"; break; fi
done
if [ -n "$cli" ]; then
  "$cli" track --frames "$work/frames" --queries assets/clip/queries.csv --out "$work/native.csv"
  python3 - "$work/aarch64.csv" "$work/native.csv" <<'PY'
import csv, sys
a, b = ([r for r in csv.DictReader(open(p))] for p in sys.argv[1:3])
assert len(a) == len(b), (len(a), len(b))
dx = max(max(abs(float(r["x"]) - float(s["x"])), abs(float(r["y"]) - float(s["y"]))) for r, s in zip(a, b))
vis = sum(r["visible"] != s["visible"] for r, s in zip(a, b))
ds = max(abs(float(r["score"]) - float(s["score"])) for r, s in zip(a, b))
print(f"aarch64 vs native x86-64 CLI: {len(a)} points, max position difference {dx} px, "
      f"{vis} visibility calls differ, max score difference {ds:.2e}")
PY
fi
