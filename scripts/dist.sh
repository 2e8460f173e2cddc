#!/usr/bin/env bash
# The release archive (issue 27): pointst3r-<version>-<target>[-embedded].tar.gz holding
#   bin/pointst3r                        the command (profile dist: stripped, fat LTO)
#   share/pointst3r/models/<bundle>/     the default bundles, where bin/pointst3r looks
#   lib/libpointst3r_c.so, include/pointst3r.h   the C library (shared) and its header
#   README.md, LICENSE, THIRD-PARTY.txt  (every linked crate's licence, from cargo metadata)
# Unpacked anywhere, `bin/pointst3r track --frames DIR --grid 8` works from any folder.
#
#   scripts/dist.sh [--target aarch64-unknown-linux-gnu] [--embed] [--out DIR]
#
# --target aarch64-unknown-linux-gnu cross-builds as scripts/capi-aarch64.sh does (rustup target
# aarch64-unknown-linux-gnu; Debian gcc-aarch64-linux-gnu libc6-dev-arm64-cross).
# --embed builds the executable with the int8 bundle compiled in (`--features embed-model`) and
# ships no bundle folders: the archive is the executable, the C library and the documents.
# Both link glibc dynamically (libjpeg-turbo and everything else statically); the glibc the
# executable needs is printed.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/lib.sh
. scripts/lib.sh
target="$(rustc -vV | sed -n 's/^host: //p')"
embed=0
out=target/archives
while [ $# -gt 0 ]; do
  case "$1" in
    --target) target="$2"; shift 2 ;;
    --embed) embed=1; shift ;;
    --out) out="$2"; shift 2 ;;
    *) echo "dist.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
version="$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)"
name="pointst3r-$version-$target"
features=()
if [ "$embed" = 1 ]; then
  name="$name-embedded"
  features=(--features embed-model)
fi
host="$(rustc -vV | sed -n 's/^host: //p')"
prefix=""
tflag=()
built=target/dist
if [ "$target" != "$host" ]; then
  tflag=(--target "$target")
  built="target/$target/dist"
  case "$target" in
    aarch64-unknown-linux-gnu)
      export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
      prefix=aarch64-linux-gnu- ;;
    *) echo "dist.sh: no cross set-up for $target" >&2; exit 2 ;;
  esac
fi
cargo build --quiet --profile dist "${tflag[@]}" --bin pointst3r "${features[@]}"
cargo build --quiet --profile dist "${tflag[@]}" -p pointst3r-capi
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
root="$stage/$name"
mkdir -p "$root/bin" "$root/lib" "$root/include"
cp "$built/pointst3r" "$root/bin/"
# The shared library only: the static one is 180 MB even after LTO (every crate's objects);
# `cargo build --profile dist -p pointst3r-capi` makes it for static linking.
cp "$built/libpointst3r_c.so" "$root/lib/"
"${prefix}strip" "$root/lib/libpointst3r_c.so"
cp capi/include/pointst3r.h "$root/include/"
cp README.md LICENSE "$root/"
if [ "$embed" = 0 ]; then
  mkdir -p "$root/share/pointst3r/models"
  for b in pointst3r-small pointst3r-small-fp16 pointst3r-small-int8; do
    copy_bundle "models/$b" "$root/share/pointst3r/models/$b"
  done
fi
{
  echo "Crates linked into bin/pointst3r and lib/libpointst3r_c (name version: licence), from"
  echo "\`cargo metadata\` for $target. libjpeg-turbo (through mozjpeg-sys) is built from source:"
  echo "\"This software is based in part on the work of the Independent JPEG Group.\""
  echo
  cargo metadata --format-version 1 --filter-platform "$target" | python3 -c '
import json, sys
m = json.load(sys.stdin)
nodes = {n["id"]: n for n in m["resolve"]["nodes"]}
pkgs = {p["id"]: p for p in m["packages"]}
# what is linked: the normal (not dev, not build) dependencies of the command and the C library
todo = [i for i, p in pkgs.items() if p["name"] in ("pointst3r", "pointst3r-capi") and not p.get("source")]
seen = set()
while todo:
    i = todo.pop()
    if i in seen:
        continue
    seen.add(i)
    for d in nodes[i]["deps"]:
        if any(k["kind"] is None for k in d["dep_kinds"]):
            todo.append(d["pkg"])
for p in sorted((pkgs[i] for i in seen if pkgs[i].get("source")), key=lambda p: (p["name"], p["version"])):
    print("%s %s: %s" % (p["name"], p["version"], p.get("license") or "see " + str(p.get("license_file"))))
'
} > "$root/THIRD-PARTY.txt"
mkdir -p "$out"
tar -C "$stage" -czf "$out/$name.tar.gz" "$name"
exe="$root/bin/pointst3r"
glibc="$("${prefix}objdump" -T "$exe" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)"
echo "$out/$name.tar.gz: $(du -m "$out/$name.tar.gz" | cut -f1) MB; bin/pointst3r $(du -m "$exe" | cut -f1) MB, needs $glibc; libpointst3r_c.so $(du -m "$root/lib/libpointst3r_c.so" | cut -f1) MB"
