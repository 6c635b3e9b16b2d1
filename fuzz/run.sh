#!/usr/bin/env bash
# Runs every fuzz target for SECONDS (default 600) each, one after another, and prints the
# executions per target. Needs nightly and cargo-fuzz (`cargo install cargo-fuzz`).
# Crashes land in fuzz/artifacts/<target>/; turn each into a regression test in
# tests/fuzz_regressions.rs before fixing it.
set -euo pipefail
cd "$(dirname "$0")"
secs=${1:-600}
targets=${TARGETS:-$(cargo +nightly fuzz list)}
for t in $targets; do
  mkdir -p corpus/"$t" logs
  echo "== $t: ${secs}s"
  cargo +nightly fuzz run -s none "$t" corpus/"$t" seeds/"$t" -- -max_total_time="$secs" -rss_limit_mb=4096 \
    -print_final_stats=1 2>&1 | tee logs/"$t".log | grep -E "^(#[0-9]+.*DONE|stat::number_of_executed_units|==|SUMMARY)" || true
done
