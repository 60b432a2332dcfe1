#!/usr/bin/env bash
# README command (a): install, build, and run the main job — the embedded demo: simulator demos
# for five task groups, the three stages of the paper on 2 local workers, evaluation with and
# without refinement. The run directory is printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/build.sh
run="runs/demo-$(date +%Y%m%d-%H%M%S)"
./build/apps/covar train configs/demo.toml --workers 2 --run-dir "$run"
echo
echo "run directory: $run"
cat "$run/eval/latest.md"
