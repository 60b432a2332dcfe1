#!/usr/bin/env bash
# Builds the libFuzzer targets in build-fuzz/ (clang, ASan+UBSan, -DCOVAR_FUZZ=ON) and runs each
# for SECONDS (default 60) on its seeds, fuzz/corpus/<target>/, and its kept crash inputs,
# fuzz/regressions/<target>/ (docs/fuzzing.md). The repository's directories are only read: new
# inputs go to build-fuzz/fuzz/work/<target>/, a crash input to fuzz/crashes/<target>/.
# Prints executions and crashes per target; exits non-zero when any target crashed.
#   scripts/fuzz.sh [SECONDS] [TARGET ...]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
shift || true
targets=("$@")
[[ ${#targets[@]} -gt 0 ]] || targets=(safetensors embeddings config npy npz pickle libero libero_layout messages)

bash scripts/install-deps.sh --fuzz  # clang and libclang-rt-14-dev (idempotent)
launcher=()
if command -v ccache >/dev/null; then
  launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache -DCMAKE_C_COMPILER_LAUNCHER=ccache)
fi
CC=clang CXX=clang++ cmake -S . -B build-fuzz -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
  -DCOVAR_FUZZ=ON "${launcher[@]}" >/dev/null
cmake --build build-fuzz -j "$(nproc)"

# allocator_may_return_null: a C library's malloc of an absurd size (HDF5's metadata cache on a
# corrupt file asks for 128 TiB) returns NULL to it, as in a normal process, and the library's error
# path is what gets tested; covar's own `new` of such a size is still reported (ASan's throwing
# operator new reports out-of-memory whatever this flag says).
export ASAN_OPTIONS=detect_leaks=1:abort_on_error=0:symbolize=1:allocator_may_return_null=1
export UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
export LSAN_OPTIONS=suppressions=$PWD/fuzz/lsan.supp:print_suppressions=0  # HDF5's own leaks
failed=0
summary=()
for t in "${targets[@]}"; do
  work=build-fuzz/fuzz/work/$t
  crashes=fuzz/crashes/$t
  log=build-fuzz/fuzz/$t.log
  mkdir -p "$work" "$crashes"
  dirs=("$work" "fuzz/corpus/$t")
  [[ -d fuzz/regressions/$t ]] && dirs+=("fuzz/regressions/$t")
  # libFuzzer's crash-, leak-, timeout- and oom- inputs (not slow-unit-: those only took > 10 s).
  count() { find "$crashes" -maxdepth 1 \( -name 'crash-*' -o -name 'leak-*' -o -name 'timeout-*' -o -name 'oom-*' \) | wc -l; }
  before=$(count)
  rc=0
  "build-fuzz/fuzz/fuzz_$t" -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=25 \
    -print_final_stats=1 -artifact_prefix="$crashes/" "${dirs[@]}" >"$log" 2>&1 &
  pid=$!
  wait "$pid" || rc=$?
  rm -rf "/dev/shm/covar-fuzz-$pid"  # fuzz/fuzz.h: scratch_dir()
  runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
  [[ -n $runs ]] || runs=$(sed -n 's/^Done \([0-9]*\) runs.*/\1/p' "$log" | tail -1)
  found=$(($(count) - before))
  if [[ $rc -ne 0 ]]; then
    failed=1
    [[ $found -gt 0 ]] || found=1  # a crash libFuzzer could not save (e.g. while loading the corpus)
    echo "fuzz $t: CRASH (exit $rc), log: $log" >&2
    grep -m1 -E "^==[0-9]+==ERROR|SUMMARY|runtime error|deadly signal|uncaught exception" "$log" >&2 || true
  fi
  rmdir "$crashes" 2>/dev/null || true
  summary+=("$(printf '%-12s %12s executions %3d crashes  (%ss)' "$t" "${runs:-?}" "$found" "$seconds")")
done
printf '%s\n' "${summary[@]}"
exit $failed
