#!/usr/bin/env bash
# Crash safety by hand: builds the server and kills it with SIGKILL at random moments of twenty
# transfers (or as many as asked), restarting it each time and checking what survives.
# Usage: scripts/crash-trials.sh [TRIALS] [SEED] [SPEED_FACTOR]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p nursebot-server --bin nursebot
cargo build --release --locked -p nursebot-tests --bin nursebot-crash
NURSEBOT_BIN="$PWD/target/release/nursebot" exec target/release/nursebot-crash \
  --trials "${1:-20}" --seed "${2:-1}" --speed-factor "${3:-10}"
