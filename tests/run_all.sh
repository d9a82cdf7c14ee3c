#!/usr/bin/env bash
# Every test of Strata: formatting, the Rust workspace (unit, property, closed-loop and
# end-to-end tests), lints, and the pure-Python codec. Installs what it needs on a fresh machine: a Python
# venv in .venv with schemas/python/requirements.txt, and franka-sim with its FR3 model
# (deploy/scripts/install_franka_sim.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n== %s\n' "$*"; }

# No incremental caches (0.8 GB of a cold target/, of no use to a one-off build; a later
# plain `cargo test` rebuilds Strata's own crates once). A cold build then writes about
# 1.7 GB into target/ (`du -sm target` after this script on a fresh clone); warn early
# instead of failing with ENOSPC half way through.
export CARGO_INCREMENTAL=0
avail_mb=$(df -Pm . | awk 'NR == 2 { print $4 }')
if [ "${avail_mb:-0}" -lt 4096 ]; then
  echo "warning: only ${avail_mb} MB free on $(df -P . | awk 'NR == 2 { print $6 }'); a cold build needs about 1800 MB in target/" >&2
fi

step "python venv (.venv)"
if [ ! -x .venv/bin/python ]; then
  if ! python3 -m venv .venv 2>/dev/null; then
    # Debian's python3 ships venv separately.
    apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    python3 -m venv .venv
  fi
fi
if grep -qv '^\s*\(#\|$\)' schemas/python/requirements.txt; then
  .venv/bin/pip install --quiet --disable-pip-version-check -r schemas/python/requirements.txt
fi
# The test tools (tests/tools.rs reads the MCAP recording with Python's mcap).
.venv/bin/pip install --quiet --disable-pip-version-check -r tests/tools/requirements.txt
# zenoh-ros2-sdk (tests/ros2.rs) reads message definitions from a folder beside it and, when
# one is missing, git-clones ROS 2's repositories: give it schemas/ros2/ instead.
.venv/bin/python tests/tools/install_ros2_msgs.py schemas/ros2
# franka-sim, pylibfranka and the hand-less FR3 model, for the Franka adapter's tests
# (tests/franka.rs); nothing is fetched at run time.
bash deploy/scripts/install_franka_sim.sh .venv
export PATH="$PWD/.venv/bin:$PATH"
python3 --version

# rustfmt and clippy come with the toolchain; say so plainly if this one lacks them.
for tool in rustfmt clippy; do
  if ! cargo "${tool/rustfmt/fmt}" --version >/dev/null 2>&1; then
    rustup component add "$tool" || { echo "error: cargo $tool is missing and could not be installed" >&2; exit 1; }
  fi
done

# Formatting first: it needs no build and fails in a second.
step "cargo fmt --all --check"
cargo fmt --all --check

step "cargo test --workspace"
cargo test --workspace --locked

# The benchmarks are not run here (they measure, they do not assert), but they must build.
# Built with the test profile, so they reuse everything `cargo test` built above (with
# `cargo build` the workspace would be compiled and linked a second time, at opt-level 0).
step "benchmarks build (cargo test --benches --no-run)"
cargo test --workspace --locked --benches --no-run

# Lints on every target (tests, benches, examples) of every crate; a warning fails.
step "cargo clippy --workspace --all-targets -- -D warnings"
cargo clippy --workspace --all-targets --locked -- -D warnings

step "python codec (schemas/python)"
python3 -m unittest discover -s schemas/python
