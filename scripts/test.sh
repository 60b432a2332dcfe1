#!/usr/bin/env bash
# README command (b): install, build, and run the whole test suite through ctest.
#   scripts/test.sh              build/ (Release) and its suite
#   scripts/test.sh --sanitize   build-san/ with -DCOVAR_SANITIZE=ON (ASan+UBSan) and the same
#                                suite there; any report fails its test (docs/fuzzing.md)
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ${1:-} == --sanitize ]]; then
  bash scripts/install-deps.sh
  launcher=()
  if command -v ccache >/dev/null; then
    launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache -DCMAKE_C_COMPILER_LAUNCHER=ccache)
  fi
  # The Python module is left out: Debian's python3 is not built with ASan, so loading an
  # instrumented module into it needs LD_PRELOAD tricks that test nothing of covar's.
  cmake -S . -B build-san -G Ninja -DCMAKE_BUILD_TYPE=Release -DCOVAR_SANITIZE=ON \
    -DCOVAR_PYTHON=OFF "${launcher[@]}"
  cmake --build build-san -j "$(nproc)"
  # UBSan only prints by default; halting makes undefined behaviour fail the test that hit it.
  export ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
  ctest --test-dir build-san --output-on-failure -j "$(nproc)"
  exit
fi
bash scripts/build.sh
ctest --test-dir build --output-on-failure -j "$(nproc)"
