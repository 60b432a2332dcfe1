#!/usr/bin/env bash
# README command (b): install (training, test and benchmark packages), build, and run the whole
# test suite through ctest.
#   scripts/test.sh              build/ (Release, -march=native) and its suite
#   scripts/test.sh --sanitize   build-san/ with -DCOVAR_SANITIZE=ON (ASan+UBSan) and the same
#                                suite there; any report fails its test (docs/fuzzing.md)
#   scripts/test.sh --portable   build-portable/ with -DCOVAR_NATIVE=OFF (x86-64 baseline, no
#                                -march=native): the binary, the numerics, checkpoint and
#                                determinism tests, the bitwise worker-count parity, the install
#                                and completion tests (a quick subset; CI runs it)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh --test
# The parts that need test packages are AUTO by default (CMakeLists.txt); here they must be built.
parts=(-DCOVAR_BUILD_TESTS=ON -DCOVAR_BUILD_BENCH=ON -DCOVAR_PYTHON=ON)
launcher=()
if command -v ccache >/dev/null; then
  launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache -DCMAKE_C_COMPILER_LAUNCHER=ccache)
fi
case ${1:-} in
  --sanitize)
    # The Python module is left out: Debian's python3 is not built with ASan, so loading an
    # instrumented module into it needs LD_PRELOAD tricks that test nothing of covar's.
    cmake -S . -B build-san -G Ninja -DCMAKE_BUILD_TYPE=Release -DCOVAR_SANITIZE=ON \
      -DCOVAR_BUILD_TESTS=ON -DCOVAR_BUILD_BENCH=ON -DCOVAR_PYTHON=OFF "${launcher[@]}"
    cmake --build build-san -j "$(nproc)"
    # UBSan only prints by default; halting makes undefined behaviour fail the test that hit it.
    export ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
    ctest --test-dir build-san --output-on-failure -j "$(nproc)"
    ;;
  --portable)
    cmake -S . -B build-portable -G Ninja -DCMAKE_BUILD_TYPE=Release -DCOVAR_NATIVE=OFF \
      -DCOVAR_BUILD_TESTS=ON -DCOVAR_BUILD_BENCH=OFF -DCOVAR_PYTHON=OFF "${launcher[@]}"
    # Every library and the binary, and only the test programs of the subset.
    cmake --build build-portable -j "$(nproc)" --target covar covar_completion comm_peer test_core \
      test_layers test_determinism test_covar test_flow test_optim test_checkpoint test_resume \
      test_crypto test_pipeline
    # All tests of those programs but the long pipeline ones, which the native suite runs; of
    # those, the tiny three-stage run and the 0/1/2/3-worker bitwise parity.
    ctest --test-dir build-portable --output-on-failure -j "$(nproc)" \
      -E '_NOT_BUILT$|^Pipeline\.|^Faults\.|^Python\.'
    ctest --test-dir build-portable --output-on-failure -j "$(nproc)" \
      -R '^Pipeline\.(TinyThreeStagesTwoWorkersWritesTheRunDirectory|WeightsBitwiseEqualForZeroOneTwoThreeWorkers)$'
    ;;
  "")
    bash scripts/build.sh "${parts[@]}"
    ctest --test-dir build --output-on-failure -j "$(nproc)"
    ;;
  *)
    echo "usage: scripts/test.sh [--sanitize | --portable]" >&2
    exit 2
    ;;
esac
