#!/usr/bin/env bash
# One sitting of covar against PyTorch at its best (issue 17; docs/performance.md, "Fourth
# sitting"): for each round and T = 1, 2 threads, in this order, covar fp32, PyTorch fp32 after its
# own search (OpenBLAS build x OMP_WAIT_POLICY x core type), covar bf16, PyTorch autocast bf16
# after its search. Alternated so that the machine's drift shows in every pair.
#   bench/sitting.sh [OUT_DIR] [ROUNDS]     (default /tmp/covar-sitting, 2 rounds; ~15 min a round)
# COVAR=path/to/covar picks the binary (default build/apps/covar; covar-bench must sit beside it).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/covar-sitting}
ROUNDS=${2:-2}
COVAR=${COVAR:-build/apps/covar}
mkdir -p "$OUT"
lscpu | grep -E "Model name|Flags" > "$OUT/cpu.txt"
for R in $(seq 1 "$ROUNDS"); do
  for T in 1 2; do
    "$COVAR" bench configs/bench.toml --threads "$T" --steps 20 --json "$OUT/covar-fp32-r$R-t$T.json" \
      > "$OUT/covar-fp32-r$R-t$T.log" 2>&1
    /usr/bin/python3 bench/torch_baseline.py --threads "$T" --covar "$COVAR" --json "$OUT/torch-fp32-r$R-t$T.json" \
      > "$OUT/torch-fp32-r$R-t$T.log" 2>&1
    "$COVAR" bench configs/bench.toml train.precision=bf16 --threads "$T" --steps 20 \
      --json "$OUT/covar-bf16-r$R-t$T.json" > "$OUT/covar-bf16-r$R-t$T.log" 2>&1
    /usr/bin/python3 bench/torch_baseline.py --threads "$T" --autocast bf16 --covar "$COVAR" \
      --json "$OUT/torch-bf16-r$R-t$T.json" > "$OUT/torch-bf16-r$R-t$T.log" 2>&1
    echo "round $R, $T thread(s) done $(date +%T)"
  done
done
