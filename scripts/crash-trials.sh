#!/usr/bin/env bash
# Crash safety by hand: builds the server and kills it with SIGKILL at random moments of twenty
# transfers (or as many as asked, at 20× real time unless told), restarting it each time and
# checking what survives.
# Usage: scripts/crash-trials.sh [TRIALS] [SEED] [SPEED_FACTOR]
set -euo pipefail
cd "$(dirname "$0")/.."
# The test profile's build (the one `cargo test` makes), so a tested tree needs no second build.
cargo build --locked -p nursebot-server --bin nursebot -p nursebot-tests --bin nursebot-crash
exec target/debug/nursebot-crash --trials "${1:-20}" --seed "${2:-1}" --speed-factor "${3:-20}"
