#!/bin/bash
# A Ray cluster of RAY_NODES `ray start` nodes (default 2: a head and a worker joined by --address) on this
# machine, loopback only, to try `--ray-address` end to end; runs COMMAND against it, then stops what it started.
#
#   unshare -n deploy/ray/loopback-cluster.sh mimir eval ... --worker ray --ray-address 127.0.0.1:6390
#
# It must run in a network namespace that has nothing but loopback (`unshare -n`, as root): Ray 2.x replaces a
# node address of 127.0.0.1 by the machine's routable address whenever it finds one, and a worker node joining
# 127.0.0.1 has no switch to keep it, so on the host the nodes would listen on that address; in the namespace
# there is none to find. Usage statistics off, no dashboard, workers at nice 0. Every listening socket of the namespace (only this
# cluster and COMMAND live there) is written to $RAY_LOGS/listening.txt, sampled every 2 s, as /proc/net/tcp's
# hex local_address.
set -u
PORT=${RAY_PORT:-6390}
NODES=${RAY_NODES:-2}
CPUS=${RAY_CPUS_PER_NODE:-1}
LOGS=${RAY_LOGS:-/tmp/mimir-ray-cluster}
RAY=${RAY:-ray}
mkdir -p "$LOGS"
if ip -o link show | grep -qv ': lo:'; then
  echo "loopback-cluster.sh: this network namespace has interfaces besides lo; run it under unshare -n" >&2
  exit 2
fi
ip link set lo up
export RAY_USAGE_STATS_ENABLED=0
# Ray's workers run at nice 15 unless told otherwise: on a shared machine that starves them (docs/performance.md)
export RAY_worker_niceness=${RAY_worker_niceness:-0}
PIDS=()
listening() { cat /proc/net/tcp /proc/net/tcp6 | awk '$4=="0A"{print $2}' >> "$LOGS/listening.txt"; }
nodes_up() { "$RAY" status --address "127.0.0.1:$PORT" 2>/dev/null | grep -c ' node_'; }
stop() {
  [ -n "${SAMPLER:-}" ] && kill "$SAMPLER" 2>/dev/null
  for ((i = ${#PIDS[@]} - 1; i >= 0; i--)); do kill "${PIDS[$i]}" 2>/dev/null; sleep 2; done
  sleep 3
  for p in $(ps -o pid= --ppid $$); do kill "$p" 2>/dev/null; done
}
trap stop EXIT
: > "$LOGS/listening.txt"
"$RAY" start --head --node-ip-address 127.0.0.1 --port "$PORT" --include-dashboard=false --disable-usage-stats \
  --num-cpus "$CPUS" --block > "$LOGS/node0.log" 2>&1 &
PIDS+=($!)
for _ in $(seq 90); do [ "$(nodes_up)" -ge 1 ] && break; sleep 1; done
for ((n = 1; n < NODES; n++)); do
  "$RAY" start --address "127.0.0.1:$PORT" --num-cpus "$CPUS" --disable-usage-stats --block > "$LOGS/node$n.log" 2>&1 &
  PIDS+=($!)
done
for _ in $(seq 90); do [ "$(nodes_up)" -ge "$NODES" ] && break; sleep 1; done
if [ "$(nodes_up)" -lt "$NODES" ]; then
  echo "loopback-cluster.sh: only $(nodes_up) of $NODES nodes came up (logs in $LOGS)" >&2
  exit 1
fi
echo "loopback-cluster.sh: $NODES nodes at 127.0.0.1:$PORT" >&2
listening
( while true; do listening; sleep 2; done ) &
SAMPLER=$!
"$@"
