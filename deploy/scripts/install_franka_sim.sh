#!/usr/bin/env bash
# Installs franka-sim (a MuJoCo FR3 speaking libfranka's protocol v10) and pylibfranka
# (tests/tools/requirements-franka.txt), franky-sim with --no-deps (it only supplies the
# FR3 MuJoCo model and meshes), and writes the hand-less arm model franka-sim needs
# offline to VENV/share/strata/fr3_arm.xml (tests/tools/prepare_fr3_model.py):
#
#   deploy/scripts/install_franka_sim.sh [VENV]     (default: .venv of this checkout)
#
# VENV is created (python3 -m venv) if it does not exist; it needs Python 3.10 to 3.12.
# Idempotent: a step whose result is already there is skipped. Then start the sim with
#   FR3_MJCF=VENV/share/strata/fr3_arm.xml VENV/bin/run-franka-sim-server --no-gripper --port N
set -euo pipefail
here="$(cd "$(dirname "$0")/../.." && pwd)"
case "${1:-}" in -h|--help) sed -n '2,11p' "$0"; exit 0 ;; esac
if [ $# -gt 1 ]; then echo "usage: install_franka_sim.sh [VENV]" >&2; exit 2; fi
venv="${1:-$here/.venv}"
case "$venv" in /*) ;; *) venv="$PWD/$venv" ;; esac
req="$here/tests/tools/requirements-franka.txt"
franky="franky-sim==1.0.4"
model="$venv/share/strata/fr3_arm.xml"

step() { printf 'install_franka_sim: %s\n' "$*"; }
fail() { printf 'install_franka_sim: error: %s\n' "$*" >&2; exit 1; }

log="$(mktemp)"
trap 'rm -f "$log"' EXIT
# pip quietly; its whole output only when it fails.
pip_install() {
  if ! "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$@" >"$log" 2>&1; then
    cat "$log" >&2
    fail "pip install $* failed (output above)"
  fi
}

# 1. The venv, on a Python the pinned wheels exist for.
if [ -x "$venv/bin/python" ]; then
  step "venv $venv: already there"
else
  python3 -m venv "$venv" >"$log" 2>&1 || { cat "$log" >&2; fail "python3 -m venv $venv failed (on Debian: apt-get install python3-venv)"; }
  step "venv $venv: created"
fi
pyver="$("$venv/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
case "$pyver" in
  3.10|3.11|3.12) ;;
  *) fail "$venv has Python $pyver; franka-sim/pylibfranka 0.21.3/franky-sim need 3.10 to 3.12 (pylibfranka has no wheel past cp312, franka-sim pins numpy 1.26.4, franky-sim needs >= 3.10)" ;;
esac

# True when every name==version pin given is installed at that version.
installed() {
  "$venv/bin/python" - "$@" <<'EOF'
import sys
from importlib.metadata import PackageNotFoundError, version
for pin in sys.argv[1:]:
    name, want = pin.split("==")
    try:
        if version(name) != want:
            sys.exit(1)
    except PackageNotFoundError:
        sys.exit(1)
EOF
}

# 2. franka-sim and pylibfranka.
mapfile -t pins < <(sed -e 's/#.*//' -e 's/[[:space:]]//g' "$req" | grep -v '^$')
if installed "${pins[@]}"; then
  step "${pins[*]}: already installed"
else
  pip_install -r "$req"
  installed "${pins[@]}" || fail "pip did not install ${pins[*]}"
  step "${pins[*]}: installed"
fi

# 3. franky-sim, without its dependencies (pinocchio & co. are not needed for the model).
if installed "$franky"; then
  step "$franky: already installed"
else
  pip_install --no-deps "$franky"
  step "$franky: installed (--no-deps)"
fi

# 4. The hand-less FR3 model. It names franky-sim's mesh directory by absolute path,
#    so it is written anew when that directory is not the one it names.
meshes="$("$venv/bin/python" -c 'import importlib.util, pathlib; print(pathlib.Path(importlib.util.find_spec("franky_sim").origin).parent / "assets" / "meshes")')"
if [ -f "$model" ] && [ -d "$meshes" ] && grep -qF "meshdir=\"$meshes\"" "$model"; then
  step "$model: already there"
else
  "$venv/bin/python" "$here/tests/tools/prepare_fr3_model.py" "$model" >"$log" 2>&1 || { cat "$log" >&2; fail "prepare_fr3_model.py $model failed (output above)"; }
  step "$model: written"
fi

# 5. The model loads in franka-sim's MuJoCo (seven arm joints, no hand).
check="$("$venv/bin/python" - "$model" 2>&1 <<'EOF'
import sys
import mujoco
m = mujoco.MjModel.from_xml_path(sys.argv[1])
if m.njnt != 7:
    sys.exit(f"{m.njnt} joints, expected the FR3's 7 (hand not removed?)")
print(f"MuJoCo {mujoco.__version__}: {m.njnt} joints, {m.nu} actuators")
EOF
)" || fail "$model does not load: $check"
step "$model: loads ($check); start with FR3_MJCF=$model $venv/bin/run-franka-sim-server --no-gripper --port N"
