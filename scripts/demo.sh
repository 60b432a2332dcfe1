#!/usr/bin/env bash
# README command (a): install, build, and run the main job — the embedded demo: simulator demos
# for five task groups, the three stages of the paper on 2 local workers, evaluation with and
# without refinement. The run directory is printed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/build.sh
run="runs/demo-$(date +%Y%m%d-%H%M%S)"
./build/apps/covar train configs/demo.toml --workers 2 --run-dir "$run"
# The evaluation tables were printed as each stage ended (the last one with and without refinement,
# training and held-out phrasings); they are in $run/eval/ too.
echo
echo "run directory: $run  (tables: $run/eval/latest.md, page: $run/report.html)"
