#!/usr/bin/env bash
# Runs every cargo-fuzz target for a fixed time budget (seconds, default 900) on one core,
# corpus in fuzz/corpus/<target> seeded from fuzz/seeds/<target>, and prints one line per
# target: runs, seconds, corpus size, and whether it crashed (libFuzzer writes the crashing
# input to fuzz/artifacts/<target>/). Needs nightly and cargo-fuzz (fuzz/README.md).
#
#   scripts/fuzz-budget.sh [BUDGET_S] [TARGET ...]
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
budget=${1:-900}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(queries frames bundle npz pickle)
cargo +nightly fuzz build -O >/dev/null 2>&1
bin=target/x86_64-unknown-linux-gnu/release
log=$(mktemp -d)
echo "fuzz budget ${budget} s per target, CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(date -u +%F)"
echo "| target | runs | seconds | corpus files | result |"
echo "|---|---|---|---|---|"
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t" "artifacts/$t"
    set +e
    "$bin/$t" "corpus/$t" "seeds/$t" -max_total_time="$budget" -rss_limit_mb=4096 \
        -artifact_prefix="artifacts/$t/" -print_final_stats=1 >"$log/$t.txt" 2>&1
    rc=$?
    set -e
    runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log/$t.txt" | grep -o '[0-9]*$' || echo "?")
    secs=$(grep -o 'Done [0-9]* runs in [0-9]* second' "$log/$t.txt" | awk '{print $5}' || echo "?")
    files=$(ls "corpus/$t" | wc -l)
    if [ $rc -eq 0 ]; then result="no crash"; else result="FAILED (rc $rc, see $log/$t.txt)"; fi
    echo "| $t | $runs | ${secs:-?} | $files | $result |"
done
