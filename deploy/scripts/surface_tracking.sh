#!/usr/bin/env bash
# Surface tracking (Table II) component by component: the same set as
# deploy/surface_tracking.toml, from the stand-alone component files.
#   deploy/scripts/surface_tracking.sh [--lockstep] [--duration S] [--endpoint EP] [--logs DIR]
d="$(cd "$(dirname "$0")/.." && pwd)"
exec "$d/scripts/start_set.sh" "$@" \
  "$d/hardware/flexible_surface.toml" \
  "$d/tasks/table2_wrench.toml" "$d/tasks/table2_circle.toml" "$d/tasks/table2_joints.toml"
