#!/usr/bin/env bash
# Benchmark s2m2's classical engine against OpenCV StereoSGBM; see README.md.
# Usage: bench/sgm-vs-opencv/run.sh [compare.py options, e.g. --out DIR --opencv-only --runs 9]
# Results go to target/sgm-bench/ unless --out is given.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="$root/target/bench-venv"

if ! "$venv/bin/python" -c 'import cv2, numpy, matplotlib' 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet opencv-python-headless numpy matplotlib
fi

case " $* " in
    *" --opencv-only "* | *" --ours-maps "*) ;;
    *) (cd "$root" && cargo build --release -p s2m2-client --bin s2m2) ;;
esac

exec "$venv/bin/python" "$here/compare.py" "$@"
