#!/bin/sh
# Chunked-transfer throughput of covar's protocol against Cyclone's ddsperf, back to back, on
# loopback with covar's XML. Usage: bench/bench_vs_ddsperf.sh BUILD_DIR [MB] [reps]
# Every process started here is waited for by its PID; ddsperf stops itself (-D).
set -eu
build=${1:?build dir}
mb=${2:-64}
reps=${3:-9}
here=$(cd "$(dirname "$0")/../.." && pwd)
export CYCLONEDDS_URI="file://$here/configs/dds/loopback.xml"   # ddsperf only: covar ignores it
out=$(mktemp -d)
echo "load: $(cut -d' ' -f1-3 /proc/loadavg)"
"$build/bench/comm_bench" "$mb" "$reps" 2>/dev/null | grep -v '^admitted'
# ddsperf, 1 MiB samples, reliable keep-all, 8 s; domain 99 (no covar run id uses it here)
ddsperf -D 10 -i 99 -k all sub >"$out/sub" 2>&1 & sub=$!
ddsperf -D 8 -i 99 -k all pub size 1MiB >"$out/pub" 2>&1 & pub=$!
wait $pub; wait $sub
echo "ddsperf 1 MiB keep-all (MB/s per second of the run):"
awk '/size 1048576/ && $10 > 100 {printf " %.0f", $16 / 8}' "$out/sub"; echo
# ddsperf ping-pong, 1 KiB, 5 s: round-trip percentiles
ddsperf -D 7 -i 98 pong >"$out/pong" 2>&1 & pong=$!
ddsperf -D 5 -i 98 ping size 1k >"$out/ping" 2>&1 & ping=$!
wait $ping; wait $pong
echo "ddsperf ping 1 KiB round trip (last report):"
grep 'size 1024 mean' "$out/ping" | tail -1 | sed 's/^.*size 1024 /  /'
echo "load: $(cut -d' ' -f1-3 /proc/loadavg)"
rm -rf "$out"
