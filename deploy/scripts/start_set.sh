#!/usr/bin/env bash
# Starts a set component by component, without the launcher: router, the simulated
# hardware, one `strata task` per task file, the combiner. Stops them all (SIGTERM, then
# SIGKILL) when the hardware reaches --duration, on Ctrl-C, or when any of them dies.
#
#   deploy/scripts/start_set.sh [options] HARDWARE.toml TASK.toml...
#     --lockstep          deterministic lockstep (hardware waits for commands, combiner for tasks)
#     --duration S        simulated seconds (default: until Ctrl-C)
#     --endpoint EP       router endpoint (default tcp/127.0.0.1:7447, tls/… with --certs)
#     --certs DIR         the secure profile (docs/SECURITY.md): every component, the router
#                         too, links over mutual TLS with its identity from DIR and applies
#                         DIR/acl.json5; make DIR with `strata certs --set D.toml --out DIR`
#                         for a deploy file D.toml whose tasks have the ids of TASK.toml…
#     --method eq26|eq27  combiner method (default eq26)
#     --logs DIR          one log per component (default out/scripts)
#   STRATA=path/to/strata overrides the binary (default: `strata` on PATH, else
#   target/release/strata of this checkout).
#
# `strata run deploy/<set>.toml` does the same from one deploy file, plus metrics.
set -euo pipefail
here="$(cd "$(dirname "$0")/../.." && pwd)"
strata="${STRATA:-}"
if [ -z "$strata" ]; then
  if command -v strata >/dev/null; then strata=strata; else strata="$here/target/release/strata"; fi
fi
lockstep=() duration=() endpoint="" method=eq26 logs=out/scripts security=()
while [ $# -gt 0 ]; do
  case "$1" in
    --lockstep) lockstep=(--lockstep); shift ;;
    --duration) duration=(--duration "$2"); shift 2 ;;
    --endpoint) endpoint="$2"; shift 2 ;;
    --method) method="$2"; shift 2 ;;
    --logs) logs="$2"; shift 2 ;;
    --certs) security=(--certs "$2"); shift 2 ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    -*) echo "start_set.sh: unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
if [ $# -lt 2 ]; then echo "usage: start_set.sh [options] HARDWARE.toml TASK.toml..." >&2; exit 2; fi
hardware="$1"; shift
if [ -z "$endpoint" ]; then
  if [ ${#security[@]} -gt 0 ]; then endpoint="tls/127.0.0.1:7447"; else endpoint="tcp/127.0.0.1:7447"; fi
fi
mkdir -p "$logs"
: > "$logs/pids"

pids=()
cleanup() {
  trap - EXIT INT TERM
  # Components first, the router last (reverse start order).
  for ((i=${#pids[@]}-1; i>=0; i--)); do kill -TERM "${pids[i]}" 2>/dev/null || true; done
  for _ in $(seq 30); do
    alive=0
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && break
    sleep 0.1
  done
  for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
}
trap cleanup EXIT
trap 'exit 130' INT TERM

start() { # NAME ARGS...
  local name="$1"; shift
  "$strata" "$@" "${security[@]}" 2>"$logs/$name.log" &
  pids+=($!)
  echo "$name $!" >> "$logs/pids"
  echo "start_set.sh: $name (pid $!): strata $*" >&2
}

start router router --listen "$endpoint"
hostport="${endpoint#*/}"
for _ in $(seq 100); do
  (exec 3<>"/dev/tcp/${hostport%:*}/${hostport##*:}") 2>/dev/null && break
  sleep 0.1
done
start lwr-sim lwr-sim --connect "$endpoint" --config "$hardware" "${lockstep[@]}" "${duration[@]}"
sim=${pids[-1]}
expect=()
for t in "$@"; do
  id="$(sed -n 's/^id *= *"\([^"]*\)".*/\1/p' "$t" | head -1)"
  start "task-$id" task --connect "$endpoint" --config "$t" "${lockstep[@]}"
  expect+=(--expect "$id")
done
if [ ${#lockstep[@]} -gt 0 ]; then
  start combiner combiner --connect "$endpoint" --method "$method" --lockstep "${expect[@]}"
else
  start combiner combiner --connect "$endpoint" --method "$method"
fi

# Until the hardware ends (its --duration), or any component dies.
while kill -0 "$sim" 2>/dev/null; do
  for p in "${pids[@]}"; do
    if ! kill -0 "$p" 2>/dev/null && [ "$p" != "$sim" ]; then
      echo "start_set.sh: $(grep " $p\$" "$logs/pids" | cut -d' ' -f1) (pid $p) exited; see $logs" >&2
      exit 1
    fi
  done
  sleep 0.2
done
wait "$sim" && status=0 || status=$?
echo "start_set.sh: lwr-sim finished (status $status); logs in $logs" >&2
exit $status
