#!/usr/bin/env bash
# Runs the NEON kernels' tests (the matcher's and the f32 matmul's, each against its scalar
# reference) for aarch64 under QEMU.
# Needs: rustup target aarch64-unknown-linux-gnu, and (Debian) qemu-user gcc-aarch64-linux-gnu
# libc6-dev-arm64-cross.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/cross}" cargo test --lib --target aarch64-unknown-linux-gnu -- matcher kernels::sgemm "$@"
