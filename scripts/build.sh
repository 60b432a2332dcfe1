#!/usr/bin/env bash
# Installs the training dependencies (no-op when present), then configures and builds covar in
# build/; the tests, benchmarks and Python module are built when their packages are present
# (AUTO, docs/building.md).
# Extra arguments go to CMake's configure step (e.g. -DCOVAR_SANITIZE=ON).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release "$@"
cmake --build build -j "$(nproc)"
