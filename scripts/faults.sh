#!/usr/bin/env bash
# The fault matrix (issue 15, docs/checkpoints.md §10): each fault driven through the real
# `covar` binary, each row's outcome checked against one run without faults.
#
#   bash scripts/faults.sh [--short] [--config FILE] [--out DIR] [--seed N]
#
# Default: configs/faults.toml (the demo's model on a 50-step schedule), 20 worker kills, 10
# coordinator kills, a 30 s SIGSTOP. --short (the suite's form, on configs/tiny.toml): one run
# per row, a 3 s stop. Prints a markdown table and exits 1 if any row failed. The disk-full row
# needs root (a tmpfs); elsewhere it is reported as skipped. Every process started is waited
# for; nothing is left running (the script's own trap kills what is left on an error).
set -uo pipefail
cd "$(dirname "$0")/.."
covar="${COVAR:-$PWD/build/apps/covar}"
short=0
config=""
out=""
seed=1
while [ $# -gt 0 ]; do
  case "$1" in
    --short) short=1 ;;
    --config) config="$2"; shift ;;
    --out) out="$2"; shift ;;
    --seed) seed="$2"; shift ;;
    *) echo "faults.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done
if [ $short = 1 ]; then
  : "${config:=configs/tiny.toml}"
  kills=1 coord_kills=1 stop_ms=3000
else
  : "${config:=configs/faults.toml}"
  kills=20 coord_kills=10 stop_ms=30000
fi
[ -x "$covar" ] || { echo "faults.sh: no covar binary at $covar (build first: bash scripts/build.sh)" >&2; exit 2; }
[ -f "$config" ] || { echo "faults.sh: $config: no such config" >&2; exit 2; }
config="$(realpath "$config")"
own_out=0
[ -n "$out" ] || { out="$(mktemp -d /tmp/covar-faults.XXXXXX)"; own_out=1; }
mkdir -p "$out"
out="$(realpath "$out")"
RANDOM=$seed
mounts=()
cleanup() {
  for m in "${mounts[@]+"${mounts[@]}"}"; do umount -l "$m" 2>/dev/null; done
  pkill -KILL -f -- "--join $out/" 2>/dev/null
}
trap cleanup EXIT

rows=()
failed=0
row() {  # fault, runs, outcome, equal-to-reference (yes/no/-), ok (1/0)
  rows+=("| $1 | $2 | $3 | $4 |")
  [ "$5" = 1 ] || failed=1
}
# The final weights_hash a run printed.
final_hash() { grep -o 'weights_hash [0-9a-f]*' "$1" | tail -1 | cut -d' ' -f2; }
# Waits until no worker of run directory $1 is left (orphans of a killed coordinator exit on
# their own within a few seconds; their parent is gone, so they are found by command line).
wait_orphans() {
  for _ in $(seq 1 600); do
    pgrep -f -- "--join $1" >/dev/null || return 0
    sleep 0.1
  done
  pkill -KILL -f -- "--join $1"
  return 1
}
train() {  # run_dir, log, extra args...
  local dir="$1" log="$2"
  shift 2
  "$covar" train "$config" --run-dir "$dir" --no-eval "data.path=$out/ref/data" "$@" >"$log" 2>&1
}

# Reference: no fault, no workers (the bitwise result every row must reproduce).
"$covar" train "$config" --workers 0 --run-dir "$out/ref" --no-eval >"$out/ref.log" 2>&1 ||
  { echo "faults.sh: the reference run failed: $out/ref.log" >&2; exit 1; }
ref="$(final_hash "$out/ref.log")"
total="$(grep -o 'done at step [0-9]*' "$out/ref.log" | tail -1 | cut -d' ' -f4)"

# 1. SIGKILL of a random worker at a random step (it kills itself mid-step; restarted).
ok=0 steps=()
for i in $(seq 1 $kills); do
  w=$((RANDOM % 2)) s=$((2 + RANDOM % (total - 2)))  # a step in [2, total - 1]
  steps+=("$w:$s")
  COVAR_FAULT_KILL_WORKER="$w:$s" train "$out/kw$i" "$out/kw$i.log" --workers 2 &&
    grep -q 'restarted 1 local worker(s)' "$out/kw$i.log" && [ "$(final_hash "$out/kw$i.log")" = "$ref" ] && ok=$((ok + 1))
done
row "SIGKILL of a worker (worker:step ${steps[*]})" $kills "$ok of $kills restarted and finished" \
  "$([ $ok = $kills ] && echo yes || echo no)" "$([ $ok = $kills ] && echo 1 || echo 0)"

# 2. SIGKILL of the coordinator at a random step, then --resume.
ok=0 steps=()
for i in $(seq 1 $coord_kills); do
  s=$((2 + RANDOM % (total - 2)))
  steps+=("$s")
  { COVAR_FAULT_KILL_COORDINATOR=$s train "$out/kc$i" "$out/kc$i.log" --workers 2; } 2>/dev/null  # no "Killed" notice
  rc=$?
  wait_orphans "$out/kc$i"
  if [ $rc = 137 ] && train "$out/kc$i" "$out/kc$i-resume.log" --workers 2 --resume &&
    [ "$(final_hash "$out/kc$i-resume.log")" = "$ref" ] &&
    [ "$(grep -v '"eval"' "$out/kc$i/metrics.jsonl" | grep -o '"step":[0-9]*' | sort | uniq -d | wc -l)" = 0 ]; then
    ok=$((ok + 1))
  fi
done
row "SIGKILL of the coordinator, then --resume (step ${steps[*]})" $coord_kills \
  "$ok of $coord_kills resumed; every step once in metrics.jsonl" \
  "$([ $ok = $coord_kills ] && echo yes || echo no)" "$([ $ok = $coord_kills ] && echo 1 || echo 0)"

# 3. SIGSTOP of a worker (every thread) past its lease, SIGCONT after stop_ms: it joins again.
s=$((2 + RANDOM % (total - 2)))
COVAR_FAULT_STOP_WORKER="0:$s:$stop_ms" train "$out/st" "$out/st.log" --workers 2 train.min_workers=2
rc=$?
h="$(final_hash "$out/st.log")"
again="$(grep -c 'joined again' "$out/st/logs/worker-0.out" 2>/dev/null)"
row "SIGSTOP of worker 0 for $((stop_ms / 1000)) s at step $s, then SIGCONT" 1 \
  "exit $rc; worker 0 joined again: $([ "${again:-0}" -ge 1 ] && echo yes || echo no)" \
  "$([ "$h" = "$ref" ] && echo yes || echo no)" "$([ $rc = 0 ] && [ "$h" = "$ref" ] && [ "${again:-0}" -ge 1 ] && echo 1 || echo 0)"

# 4. A non-finite step: skipped, counted, the same with 0 and 2 workers.
s=$((2 + RANDOM % (total - 2)))
train "$out/nf0" "$out/nf0.log" --workers 0 "train.inject_nonfinite_steps=[$s]"
rc0=$?
train "$out/nf2" "$out/nf2.log" --workers 2 "train.inject_nonfinite_steps=[$s]"
rc2=$?
h0="$(final_hash "$out/nf0.log")" h2="$(final_hash "$out/nf2.log")"
sk0="$(grep -c '"skipped":true' "$out/nf0/metrics.jsonl")" sk2="$(grep -c '"skipped":true' "$out/nf2/metrics.jsonl")"
row "NaN loss and gradient in step $s" 2 "exit $rc0 / $rc2; skipped steps $sk0 / $sk2 (0 / 2 workers); hashes equal: $([ "$h0" = "$h2" ] && echo yes || echo no)" \
  "- (a skipped step changes the weights)" "$([ $rc0 = 0 ] && [ $rc2 = 0 ] && [ "$h0" = "$h2" ] && [ "$sk0" = 1 ] && [ "$sk2" = 1 ] && echo 1 || echo 0)"

# 5. A second coordinator on the same run directory while the first runs.
COVAR_FAULT_STOP_WORKER="0:2:2000" train "$out/two" "$out/two-a.log" --workers 2 train.min_workers=2 &
first=$!
for _ in $(seq 1 600); do [ -s "$out/two/lock" ] && break; sleep 0.1; done
train "$out/two" "$out/two-b.log" --workers 2
rc_b=$?
wait $first
rc_a=$?
h="$(final_hash "$out/two-a.log")"
msg="$(tail -1 "$out/two-b.log")"
row "second coordinator on a running run directory" 1 "second: exit $rc_b, \`${msg:0:90}\`; first: exit $rc_a" \
  "$([ "$h" = "$ref" ] && echo yes || echo no)" \
  "$([ $rc_b = 1 ] && [[ "$msg" == *"is in use by"* ]] && [ $rc_a = 0 ] && [ "$h" = "$ref" ] && echo 1 || echo 0)"

# 6. Disk full (a tmpfs that fills in the middle of the run), then room again and --resume.
if [ "$(id -u)" = 0 ] && mkdir -p "$out/full" && mount -t tmpfs -o size=2400k tmpfs "$out/full" 2>/dev/null; then
  mounts+=("$out/full")
  train "$out/full/run" "$out/full.log" --workers 2
  rc=$?
  msg="$(tail -1 "$out/full.log")"
  mount -o remount,size=256m "$out/full"
  train "$out/full/run" "$out/full-resume.log" --workers 2 --resume
  rc2=$?
  h="$(final_hash "$out/full-resume.log")"
  leftovers="$(find "$out/full/run" -name '*.tmp*' | wc -l)"
  umount "$out/full" && mounts=()
  row "disk full (2400 KiB tmpfs), then room and --resume" 1 \
    "exit $rc, \`${msg:0:90}…\`; then exit $rc2; temporaries left: $leftovers" "$([ "$h" = "$ref" ] && echo yes || echo no)" \
    "$([ $rc = 1 ] && [[ "$msg" == *"No space left on device"* ]] && [ $rc2 = 0 ] && [ "$h" = "$ref" ] && echo 1 || echo 0)"
else
  row "disk full" 0 "skipped: needs root to mount a tmpfs" "-" 1
fi

# 7. A resume to an older checkpoint: the later ones are moved aside, the run ends as the reference.
train "$out/old" "$out/old.log" --workers 2
older="$(ls "$out/old/checkpoints" | grep '^step-' | head -1)"
train "$out/old" "$out/old-resume.log" --workers 2 --resume "$out/old/checkpoints/$older"
rc=$?
h="$(final_hash "$out/old-resume.log")"
aside="$(ls -d "$out/old/checkpoints"/abandoned-* 2>/dev/null | wc -l)"
row "resume to the older $older after the run ended" 1 "exit $rc; abandoned timelines moved aside: $aside" \
  "$([ "$h" = "$ref" ] && echo yes || echo no)" "$([ $rc = 0 ] && [ "$h" = "$ref" ] && [ "$aside" = 1 ] && echo 1 || echo 0)"

echo "fault matrix: $(basename "$config"), reference weights_hash $ref ($total steps), runs in $out"
echo
echo "| fault | runs | outcome | weights equal to the reference |"
echo "|---|---|---|---|"
printf '%s\n' "${rows[@]}"
# A temporary directory of our own is removed when every row passed (kept to look at otherwise).
if [ $failed = 0 ] && [ $own_out = 1 ]; then rm -rf "$out"; fi
exit $failed
