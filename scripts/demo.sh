#!/usr/bin/env bash
# README command (a): install, build, and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/build.sh
./build/apps/covar --help
