#!/bin/bash
# A machine set up for training only (scripts/install-deps.sh without --test) has no GoogleTest,
# Google Benchmark or pybind11. CMake's own switch CMAKE_DISABLE_FIND_PACKAGE_<name> makes them
# unfindable here: the default configure (what scripts/demo.sh runs) must succeed, say what it
# skips and how to get it, and generate no target that needs them; asking for tests with
# COVAR_BUILD_TESTS=ON must fail and name the flag to install them.
#   test_training_only.sh SOURCE_DIR
set -uo pipefail
src=$1
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
hide=(-DCMAKE_DISABLE_FIND_PACKAGE_GTest=ON -DCMAKE_DISABLE_FIND_PACKAGE_benchmark=ON
      -DCMAKE_DISABLE_FIND_PACKAGE_pybind11=ON)
generator=()
command -v ninja >/dev/null && generator=(-G Ninja)
fail() { echo "FAIL: $*"; exit 1; }

cmake -S "$src" -B "$tmp/b" "${generator[@]}" "${hide[@]}" >"$tmp/log" 2>&1 || { cat "$tmp/log"; fail "configure"; }
for line in "covar: GoogleTest not found: COVAR_BUILD_TESTS is off (bash scripts/install-deps.sh --test)" \
            "covar: Google Benchmark not found: COVAR_BUILD_BENCH is off (bash scripts/install-deps.sh --test)" \
            "covar: pybind11 and Python 3 headers not found: COVAR_PYTHON is off (bash scripts/install-deps.sh --python)"; do
  grep -qF -- "$line" "$tmp/log" || { cat "$tmp/log"; fail "no line '$line'"; }
  echo "ok    $line"
done
cmake --build "$tmp/b" --target help >"$tmp/targets" 2>&1 || fail "target list"  # Ninja: "NAME: phony"
grep -q '^covar: ' "$tmp/targets" || fail "no covar target"
for t in test_core bench_core covar_python gtest; do
  if grep -q "^$t: " "$tmp/targets"; then fail "target $t generated without its packages"; fi
done
echo "ok    covar generated; no test, benchmark or Python targets"

if cmake -S "$src" -B "$tmp/on" "${generator[@]}" "${hide[@]}" -DCOVAR_BUILD_TESTS=ON >"$tmp/log-on" 2>&1; then
  fail "COVAR_BUILD_TESTS=ON configured without GoogleTest"
fi
grep -qF "COVAR_BUILD_TESTS=ON needs GoogleTest (bash scripts/install-deps.sh --test)" "$tmp/log-on" ||
  { cat "$tmp/log-on"; fail "COVAR_BUILD_TESTS=ON without GoogleTest: no clear error"; }
echo "ok    COVAR_BUILD_TESTS=ON without GoogleTest: COVAR_BUILD_TESTS=ON needs GoogleTest (bash scripts/install-deps.sh --test)"
