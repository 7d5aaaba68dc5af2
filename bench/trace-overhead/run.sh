#!/usr/bin/env bash
# What tracing costs: `s2m2 bench` through a daemon with the recorder off,
# with it on (`s2m2 trace` recording, clients with S2M2_TRACE=1), and
# through binaries built without it (BASELINE_BIN: a folder holding s2m2d
# and s2m2 built from a commit before traces). The new binaries are the
# release build (`cargo build --release --bins`, in $CARGO_TARGET_DIR or
# target/).
#
#   bench/trace-overhead/run.sh BASELINE_BIN [ROUNDS]
#
# Each round runs the three in turn on one warm machine; the script prints
# one JSON line per run (frames/s and round-trip p50/p99) for the medians.
set -euo pipefail
cd "$(dirname "$0")/../.."
baseline=${1:?a folder with the baseline s2m2d and s2m2}
rounds=${2:-3}
new=${CARGO_TARGET_DIR:-target}/release
ckpt=core/tests/fixtures/tiny/weights.pth
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp/s2m2-bench-xdg}
mkdir -p "$XDG_RUNTIME_DIR"
out=$(mktemp -d)

# run LABEL BIN_DIR TRACE(0|1) MODE(transport|tiny) SIZE FRAMES
run() {
    local label=$1 bin=$2 traced=$3 mode=$4 size=$5 frames=$6
    local prefix="tro$$_${RANDOM}_"
    local extra=(--checkpoint "$ckpt")
    [ "$mode" = transport ] && extra+=(--transport-only)
    "$bin/s2m2d" --ipc-prefix "$prefix" "${extra[@]}" >"$out/d.log" 2>&1 &
    local daemon=$!
    until "$bin/s2m2" status --ipc-prefix "$prefix" --timeout 1 >/dev/null 2>&1; do
        kill -0 "$daemon" 2>/dev/null || { cat "$out/d.log" >&2; exit 1; }
        sleep 0.1
    done
    local rec=""
    if [ "$traced" = 1 ]; then
        "$new/s2m2" trace --ipc-prefix "$prefix" --seconds 3600 --out "$out/t.json" 2>"$out/t.log" &
        rec=$!
        until grep -q recording "$out/t.log" 2>/dev/null; do sleep 0.05; done
    fi
    local json
    json=$(S2M2_TRACE=$traced "$bin/s2m2" bench --ipc-prefix "$prefix" --clients 2 \
        --frames "$frames" --warmup 20 --size "$size" --json)
    if [ -n "$rec" ]; then kill -INT "$rec"; wait "$rec" || true; fi
    kill -INT "$daemon"; wait "$daemon" || true
    python3 - "$label" "$mode" "$size" "$json" <<'PY'
import json, sys
label, mode, size, j = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
rt = j["overall"]["round_trip"]
print(json.dumps({"run": label, "mode": mode, "size": size,
                  "frames_per_s": round(j["frames_per_s"], 1),
                  "p50_ms": rt["p50_ns"] / 1e6, "p99_ms": rt["p99_ns"] / 1e6}))
PY
}

for r in $(seq "$rounds"); do
    for mode in "transport 640x480 2000" "tiny 256x128 150"; do
        set -- $mode
        run baseline "$baseline" 0 "$1" "$2" "$3"
        run off "$new" 0 "$1" "$2" "$3"
        run on "$new" 1 "$1" "$2" "$3"
    done
done
rm -rf "$out"
