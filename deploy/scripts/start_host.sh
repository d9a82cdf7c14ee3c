#!/usr/bin/env bash
# Starts the part of a set across hosts that belongs to one host ([hosts] and [placement]
# of the deploy file; docs/SECURITY.md, "Across hosts"). Run it on every host of the set,
# each with the same certificate directory (or at least its own identities, ca.crt and
# acl.json5, from `strata certs --set FILE --out DIR`):
#
#   deploy/scripts/start_host.sh FILE HOST --certs DIR [strata run options…]
#
# The hardware's host runs the launcher (progress, recording, metrics, add-task); the
# other hosts' parts end when the hardware has been gone for 5 s (a shorter cut link is
# ridden out: the components rejoin). STRATA=path/to/strata overrides the
# binary (default: `strata` on PATH, else target/release/strata of this checkout).
set -euo pipefail
here="$(cd "$(dirname "$0")/../.." && pwd)"
case "${1:-}" in -h|--help) sed -n '2,12p' "$0"; exit 0 ;; esac
if [ $# -lt 2 ]; then echo "usage: start_host.sh FILE HOST --certs DIR [strata run options…]" >&2; exit 2; fi
strata="${STRATA:-}"
if [ -z "$strata" ]; then
  if command -v strata >/dev/null; then strata=strata; else strata="$here/target/release/strata"; fi
fi
file="$1" host="$2"; shift 2
exec "$strata" run "$file" --host "$host" --secure --out "out/$(basename "$file" .toml)-$host" "$@"
