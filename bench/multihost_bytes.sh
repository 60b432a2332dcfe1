#!/usr/bin/env bash
# Bytes per step per node on real links (issue 18, acceptance): the bench run (configs/bench.toml,
# B = 8 in 8 shards) with the coordinator and 1, 2, 3 workers each in a network namespace of its
# own, joined through a bridge by veth pairs (10.250.0.x; nothing leaves the machine), in both
# reduction modes. Each node's bytes are its veth's tx/rx counters (IP, UDP and RTPS headers, the
# seals and DDS's acknowledgements included): a run of STEPS steps less a run of 4 steps, divided
# by the steps between, so that joining, discovery and shutdown cancel out; `covar plan` prints
# its own figures beside them. With
# --shape, every host's link is shaped (netem 1 Gbit/s, 0.5 ms, 0.1% loss where the kernel has
# netem, else a 1 Gbit/s token bucket) and the step's median is set against
# `covar plan --link 1,0.5` (or 1,0: the token bucket adds no delay).
#   sudo bench/multihost_bytes.sh [--build DIR] [--steps N] [--workers "1 2 3"] [--modes "workers coordinator"]
#                                 [--shape] [--gflops G]
# Needs root and iproute2; removes every namespace it made, and reaps every process, on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
build=build steps=12 counts="1 2 3" modes="workers coordinator" shape=0 gflops=100 link=""
while [[ $# -gt 0 ]]; do
  case $1 in
    --build) build=$2; shift 2 ;;
    --steps) steps=$2; shift 2 ;;
    --workers) counts=$2; shift 2 ;;
    --modes) modes=$2; shift 2 ;;
    --shape) shape=1; shift ;;
    --gflops) gflops=$2; shift 2 ;;  # per worker, for the plan's projection
    *) echo "multihost_bytes: unknown argument $1" >&2; exit 2 ;;
  esac
done
[[ $(id -u) -eq 0 ]] || { echo "multihost_bytes: needs root (network namespaces)" >&2; exit 2; }
covar=$PWD/$build/apps/covar
[[ -x $covar ]] || { echo "multihost_bytes: no $covar (build first)" >&2; exit 2; }
tag=mb$$
work=$(mktemp -d /tmp/covar-multihost-bytes.XXXXXX)
made=() pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  for ns in "${made[@]}"; do ip netns del "$ns" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
ip netns add "${tag}hub" && made+=("${tag}hub")
ip -n "${tag}hub" link add br0 type bridge
ip -n "${tag}hub" link set br0 up
host() {  # host NAME N: namespace TAGNAME with veth TAGNAME at 10.250.0.N on the bridge
  local ns=$tag$1
  ip netns add "$ns" && made+=("$ns")
  ip link add "$ns" type veth peer name "${ns}b"
  ip link set "$ns" netns "$ns"
  ip link set "${ns}b" netns "${tag}hub"
  ip -n "${tag}hub" link set "${ns}b" master br0 up
  ip -n "$ns" addr add "10.250.0.$2/24" dev "$ns"
  ip -n "$ns" link set "$ns" up
  ip -n "$ns" link set lo up
  if [[ $shape == 1 ]]; then
    if ip netns exec "$ns" tc qdisc add dev "$ns" root netem rate 1gbit delay 0.5ms loss 0.1% 2>/dev/null; then
      link=1,0.5
    else  # a kernel without sch_netem: rate only
      ip netns exec "$ns" tc qdisc add dev "$ns" root tbf rate 1gbit burst 256kb latency 50ms
      link=1,0
    fi
  fi
}
host c 1
for i in 1 2 3; do host "w$i" $((i + 1)); done
if [[ $shape == 1 ]]; then
  echo "links: $(ip netns exec "${tag}c" tc qdisc show dev "${tag}c" | head -1)"
fi
counters() {  # "tx rx" of host NAME's veth
  local ns=$tag$1
  echo "$(ip netns exec "$ns" cat /sys/class/net/"$ns"/statistics/tx_bytes) $(ip netns exec "$ns" cat /sys/class/net/"$ns"/statistics/rx_bytes)"
}
mb() { awk -v b="$1" -v n="$2" 'BEGIN { printf "%.1f", b / n / 1e6 }'; }
common=(model.action_dim=4 train.global_batch=8 --no-eval)
# One run of S steps with N workers in MODE: sets tx[h], rx[h] to each host's bytes over the whole
# run (joins, discovery and shutdown included) and median to the median step time after step 2.
declare -A tx rx
one_run() {
  local n=$1 mode=$2 s=$3 run=$work/run-$1-$2-$3 peers coord h a b
  peers=$(for i in $(seq 1 "$n"); do printf '"10.250.0.%d",' $((i + 1)); done)
  declare -A t0 r0
  for h in c $(seq -f 'w%g' 1 "$n"); do read -r t0[$h] r0[$h] < <(counters "$h"); done
  ip netns exec "${tag}c" "$covar" train configs/bench.toml --workers 0 --listen 10.250.0.1 --run-dir "$run" \
    "train.reduce=$mode" "train.min_workers=$n" "dds.peers=[${peers%,}]" "stages.0.steps=$s" "${common[@]}" \
    dds.shared_memory=false \
    >"$work/c.txt" 2>&1 &
  coord=$!
  pids=("$coord")
  for _ in $(seq 600); do [[ -f $run/join.json ]] && break; sleep 0.1; done
  [[ -f $run/join.json ]] || { echo "no join file: $(tail -3 "$work/c.txt")" >&2; exit 1; }
  for i in $(seq 1 "$n"); do
    mkdir -p "$work/w$i"
    cp "$run/join.json" "$work/w$i/join.json"
    # A fixed id: the chain is in id order, so host i has the same place in both runs.
    ip netns exec "${tag}w$i" "$covar" worker --join "$work/w$i/join.json" --worker-id $((i - 1)) \
      >"$work/w$i.txt" 2>&1 &
    pids+=("$!")
  done
  wait "$coord" || { echo "coordinator failed: $(tail -3 "$work/c.txt")" >&2; exit 1; }
  for p in "${pids[@]}"; do wait "$p" || { echo "a worker failed: $(tail -3 "$work"/w*.txt)" >&2; exit 1; }; done
  pids=()
  if grep -q "given up" "$work/c.txt"; then echo "    (the chain was given up: $(grep -m1 'given up' "$work/c.txt"))"; fi
  for h in c $(seq -f 'w%g' 1 "$n"); do
    read -r a b < <(counters "$h")
    tx[$h]=$((a - t0[$h])) rx[$h]=$((b - r0[$h]))
  done
  median=$(python3 -c "
import json, statistics
m = [json.loads(l) for l in open('$run/metrics.jsonl') if 'step_seconds' in l][2:]
f = lambda k: statistics.median(x[k] for x in m)
print(f'{f(\"step_seconds\"):.3f} (compute {f(\"time_compute_s\"):.3f}, transfer {f(\"time_transfer_s\"):.3f})')")
}
mb() { awk -v b="$1" -v n="$2" 'BEGIN { printf "%.1f", b / n / 1e6 }'; }
short=4
echo "lscpu: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs; bytes per step: (a ${steps}-step run − a ${short}-step run) / $((steps - short))"
printf '%-3s %-12s %-28s %-28s %s\n' N reduce "coordinator out / in (MB)" "worker out / in (MB, each)" "step median after step 2 (s)"
for n in $counts; do
  for mode in $modes; do
    one_run "$n" "$mode" "$short"
    declare -A tx0 rx0
    for h in "${!tx[@]}"; do tx0[$h]=${tx[$h]} rx0[$h]=${rx[$h]}; done
    one_run "$n" "$mode" "$steps"
    k=$((steps - short))
    wout="" win=""
    for i in $(seq 1 "$n"); do
      wout+="$(mb $((tx[w$i] - tx0[w$i])) $k)/"
      win+="$(mb $((rx[w$i] - rx0[w$i])) $k)/"
    done
    printf '%-3s %-12s %-28s %-28s %s\n' "$n" "$mode" "$(mb $((tx[c] - tx0[c])) $k) / $(mb $((rx[c] - rx0[c])) $k)" \
      "${wout%/} / ${win%/}" "$median"
    plan_args=(plan configs/bench.toml --workers "$n" model.action_dim=4 train.global_batch=8 --gflops "$gflops")
    [[ $shape == 1 ]] && plan_args+=(--link "$link")
    plan=$("$covar" "${plan_args[@]}" 2>&1 |
      awk -v m="$mode" '/train.reduce = /{on = index($0, "\"" m "\"") > 0; next} on {sub(/^ +/, ""); printf "%s; ", $0}')
    echo "    plan: ${plan%; }"
    unset tx0 rx0
  done
done
