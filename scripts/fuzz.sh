#!/usr/bin/env bash
# Runs the cargo-fuzz targets in fuzz/ (nightly), one after the other on one core:
#   scripts/fuzz.sh [target] [seconds]     (default: every target, 180 s each)
# Installs cargo-fuzz if it is missing. A crash leaves its input in fuzz/artifacts/<target>/; copy
# it to fuzz/regressions/<target>/ once fixed, where `cargo test` replays it on stable.
set -euo pipefail
cd "$(dirname "$0")/.."

target="${1:-all}"
seconds="${2:-180}"
targets=(config cli_jsonl grpc_command rest_input)

if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    cargo install cargo-fuzz
fi

run() {
    local t="$1"
    mkdir -p "fuzz/corpus/$t"
    # Valid inputs (fuzz/seeds/) and the kept crashing ones (fuzz/regressions/) seed the corpus,
    # so that a run starts from well-formed files and from what once broke.
    local seeds=()
    for d in "fuzz/seeds/$t" "fuzz/regressions/$t"; do
        if [ -d "$d" ]; then seeds+=("$d"); fi
    done
    # One in-process fuzzer is one core (-jobs=N would only fork it into log files). An input that
    # takes over 10 s or makes the target use over 2 GB is a finding, as a panic is.
    cargo +nightly fuzz run "$t" "fuzz/corpus/$t" "${seeds[@]}" -- \
        -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 \
        -print_final_stats=1
}

if [ "$target" = all ]; then
    for t in "${targets[@]}"; do run "$t"; done
else
    run "$target"
fi
