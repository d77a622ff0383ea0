#!/usr/bin/env bash
# Measures this machine's wake-up latency with cyclictest (Debian's rt-tests):
# one thread, 1 kHz (-i 1000 us), 60 s (-l 60000), memory locked (-m),
# SCHED_FIFO 80 (-p 80) where permitted, 1 us histogram up to 2 ms (-h 2000).
# Prints min/avg/max and p50/p99/p99.9 latency in us, and one machine-readable
# line `CYCLICTEST_JSON {...}`.
#
# Env: CYCLICTEST_LOOPS (default 60000), CYCLICTEST_INTERVAL_US (1000),
#      CYCLICTEST_PRIO (80), CYCLICTEST_CPU (pin the thread, -a N; default none),
#      CYCLICTEST_HIST_US (2000).
# Compare with hil-tests/tests/timing_1khz.rs (TIMING_JSON), run on the same
# machine right after. See docs/deployment-rt.md.
set -euo pipefail

loops="${CYCLICTEST_LOOPS:-60000}"
interval="${CYCLICTEST_INTERVAL_US:-1000}"
prio="${CYCLICTEST_PRIO:-80}"
hist="${CYCLICTEST_HIST_US:-2000}"

if ! command -v cyclictest >/dev/null 2>&1; then
  echo "cyclictest not found: installing Debian's rt-tests" >&2
  if [ "$(id -u)" -ne 0 ]; then
    echo "error: need root to install rt-tests (apt-get install rt-tests)" >&2
    exit 1
  fi
  apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rt-tests >&2
fi

args=(-m -i "$interval" -l "$loops" -q -h "$hist")
policy="SCHED_FIFO $prio"
if command -v chrt >/dev/null 2>&1 && chrt -f "$prio" true 2>/dev/null; then
  args+=(-p "$prio")
else
  echo "warning: SCHED_FIFO $prio not permitted here (need root, CAP_SYS_NICE or rtprio in limits.conf): running SCHED_OTHER" >&2
  policy="SCHED_OTHER"
fi
if [ -n "${CYCLICTEST_CPU:-}" ]; then
  args+=(-a "$CYCLICTEST_CPU")
fi

rt=0
if [ -r /sys/kernel/realtime ] && [ "$(cat /sys/kernel/realtime)" = "1" ]; then rt=1; fi
secs=$(awk -v l="$loops" -v i="$interval" 'BEGIN { printf "%.1f", l * i / 1e6 }')
echo "cyclictest ${args[*]}  (${secs} s, ${policy}, PREEMPT_RT=${rt}, kernel: $(uname -r) $(uname -v))" >&2

out="$(mktemp)"
trap 'rm -f "$out"' EXIT
cyclictest "${args[@]}" >"$out" 2>&1 || { cat "$out" >&2; exit 1; }

# Histogram lines: "BUCKET_US COUNT" (one thread); then "# Total:", "# Min/Avg/Max
# Latencies:" and "# Histogram Overflows:" (samples >= the histogram range).
awk -v policy="$policy" -v rt="$rt" -v hist="$hist" '
  /^[0-9]+[ \t]+[0-9]+/ { b = $1 + 0; n[b] = $2 + 0; if (b > top) top = b; next }
  /^# Min Latencies:/ { min = $4 + 0 }
  /^# Avg Latencies:/ { avg = $4 + 0 }
  /^# Max Latencies:/ { max = $4 + 0 }
  /^# Histogram Overflows:/ { over = $4 + 0 }
  END {
    total = over
    for (b = 0; b <= top; b++) total += n[b]
    if (total == 0) { print "error: cyclictest printed no histogram" > "/dev/stderr"; exit 1 }
    split("0.5 0.99 0.999", qs, " ")
    for (k = 1; k <= 3; k++) {
      rank = qs[k] * total; if (rank != int(rank)) rank = int(rank) + 1
      seen = 0; p[k] = -1
      for (b = 0; b <= top; b++) { seen += n[b]; if (seen >= rank) { p[k] = b; break } }
      # In the overflow (>= hist us): report the max, which is exact.
      if (p[k] < 0) p[k] = max
    }
    printf "cyclictest latency (us): min %d  avg %d  p50 %d  p99 %d  p99.9 %d  max %d  (samples %d, >=%d us: %d)\n", min, avg, p[1], p[2], p[3], max, total, hist, over
    printf "CYCLICTEST_JSON {\"samples\":%d,\"policy\":\"%s\",\"preempt_rt\":%s,\"min_us\":%d,\"avg_us\":%d,\"p50_us\":%d,\"p99_us\":%d,\"p999_us\":%d,\"max_us\":%d,\"overflows\":%d}\n", total, policy, (rt ? "true" : "false"), min, avg, p[1], p[2], p[3], max, over
  }' "$out"
