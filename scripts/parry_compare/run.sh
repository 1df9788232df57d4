#!/usr/bin/env bash
# Build (1 job) and run the comparison pinned to the currently idler core.
# Usage: scripts/parry_compare/run.sh [all|agree|poly|bench] [repeats]   (defaults: all 15)
# Prints uptime, per-core idle and rustc beside the figures. CARGO_TARGET_DIR, if set, is honoured
# (default: scripts/parry_compare/target, ignored by the repo's `target/` rule).
set -euo pipefail
cd "$(dirname "$0")"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
cargo build --release --locked -j 1 2>&1 | tail -1
idle() { awk '/^cpu[0-9]/{print $1, $5}' /proc/stat; }
a=$(idle); sleep 2; b=$(idle)
core=$(paste <(echo "$a") <(echo "$b") | awk 'BEGIN{best=-1} {d=$4-$2; if (d>best){best=d; c=substr($1,4)}} END{print c}')
echo "per-core idle jiffies over 2 s (100/s = fully idle):"; paste <(echo "$a") <(echo "$b") | awk '{print "  " $1, $4-$2}'
echo "nproc $(nproc); $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2-)"
echo "pinned to core $core; $(uptime)"
rustc --version
taskset -c "$core" "$CARGO_TARGET_DIR/release/parry_compare" "${1:-all}" "${2:-15}"
echo "after: $(uptime)"
