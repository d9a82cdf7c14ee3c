#!/usr/bin/env python3
"""Reference joint-position motion on a Franka robot (or franka-sim) with pylibfranka.

An independent client for checking Strata's FR3 adapter: Franka's own libfranka
(0.21.3, bundled in the pylibfranka wheel) runs one smooth single-joint move with
the robot's internal joint impedance controller at 1 kHz and records every cycle.

    q_c(t) = q0 + e_J * A * (1 - cos(pi * t / T)) / 2,   t in [0, T]

q0 is the measured q of the first state of the motion, t the robot's own time
(the sum of the periods readOnce reports, 0 on the first cycle, as in libfranka's
examples), and the motion is finished (motion_finished) on the first cycle with
t >= T, where the command is exactly q0 + e_J * A.

pylibfranka 0.21.3 has no Robot.control(callback); it offers libfranka's active
control API instead (start_joint_position_control, then readOnce/writeOnce each
cycle), which applies no rate limiter and no low-pass filter: q_c goes to the
robot as computed. Realtime scheduling is not enforced (RealtimeConfig.kIgnore),
so it runs on a kernel without PREEMPT_RT; libfranka still moves the calling
thread to SCHED_FIFO 99 when it may (as root), and carries on if it may not.

libfranka always connects to TCP port 1337 (research_interface::robot::kCommandPort,
not configurable). For any other --port this script compiles (once, with cc) a
tiny LD_PRELOAD shim that rewrites connect() to port 1337 into the given port, and
re-executes itself under it; the UDP state stream needs nothing, as libfranka
tells the server its own UDP port.

CSV columns: t,q1..q7,qc1..qc7 (robot time since the motion started [s],
measured q [rad], commanded q [rad]), one row per control cycle.

Exit status: 0 on success, 1 on a libfranka error (the exception, and the
robot's last_motion_errors / current_errors when they can still be read), 2 on
bad usage.

usage: franka_joint_motion.py --host 127.0.0.1 --port N --joint J --amplitude A --duration T --out FILE.csv [--recover]
"""
import argparse
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LIBFRANKA_COMMAND_PORT = 1337
PORT_ENV = "STRATA_FRANKA_PORT"

# connect() to <any IPv4 address>:1337 goes to $STRATA_FRANKA_PORT instead.
SHIM_C = r"""
#define _GNU_SOURCE
#include <dlfcn.h>
#include <netinet/in.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>

typedef int (*connect_fn)(int, const struct sockaddr *, socklen_t);

int connect(int fd, const struct sockaddr *addr, socklen_t len) {
  static connect_fn real_connect;
  if (!real_connect) real_connect = (connect_fn)dlsym(RTLD_NEXT, "connect");
  const char *port = getenv("STRATA_FRANKA_PORT");
  if (port && addr && addr->sa_family == AF_INET && len >= (socklen_t)sizeof(struct sockaddr_in)) {
    struct sockaddr_in a;
    memcpy(&a, addr, sizeof a);
    if (ntohs(a.sin_port) == 1337) {
      a.sin_port = htons((unsigned short)atoi(port));
      return real_connect(fd, (const struct sockaddr *)&a, sizeof a);
    }
  }
  return real_connect(fd, addr, len);
}
"""

# libfranka's examples (examples_common.cpp setDefaultBehavior, and the joint
# position example's collision thresholds).
JOINT_IMPEDANCE = [3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0]  # Nm/rad
COLLISION_TORQUE = [20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0]  # Nm, lower = upper
COLLISION_FORCE = [20.0, 20.0, 20.0, 25.0, 25.0, 25.0]  # N, Nm, lower = upper


def die(msg: str, code: int = 1) -> "None":
    print(f"franka_joint_motion.py: {msg}", file=sys.stderr)
    sys.exit(code)


def shim_path() -> Path:
    """The compiled port shim, built on first use into a cache keyed by its source."""
    digest = hashlib.sha256(SHIM_C.encode()).hexdigest()[:12]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "strata"
    so = cache / f"franka_port_shim-{digest}.so"
    if so.exists():
        return so
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        die(f"libfranka only connects to port {LIBFRANKA_COMMAND_PORT}; another port needs "
            "a C compiler (cc) to build the connect() shim, and none was found")
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "shim.c"
        src.write_text(SHIM_C)
        out = Path(tmp) / "shim.so"
        r = subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(out), str(src), "-ldl"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            die(f"building the port shim with {cc} failed:\n{r.stderr}")
        tmp_so = so.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(out, tmp_so)
        tmp_so.replace(so)
    return so


def reexec_with_port_shim(port: int) -> None:
    """Run this script again with connect() to :1337 redirected to `port`."""
    if os.environ.get(PORT_ENV) == str(port):
        # Already re-executed: check the shim really is loaded.
        with open("/proc/self/maps") as f:
            if "franka_port_shim-" not in f.read():
                die("the port shim is not loaded (LD_PRELOAD ignored?)")
        return
    so = shim_path()
    env = dict(os.environ)
    env[PORT_ENV] = str(port)
    env["LD_PRELOAD"] = f"{so} {env['LD_PRELOAD']}" if env.get("LD_PRELOAD") else str(so)
    os.execve(sys.executable, [sys.executable, os.path.abspath(__file__), *sys.argv[1:]], env)


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument("--host", required=True, help="robot (or franka-sim) address")
    p.add_argument("--port", type=int, default=LIBFRANKA_COMMAND_PORT,
                   help=f"FCI TCP command port (default {LIBFRANKA_COMMAND_PORT})")
    p.add_argument("--joint", type=int, required=True, help="joint to move, 1..7")
    p.add_argument("--amplitude", type=float, required=True, help="A [rad]")
    p.add_argument("--duration", type=float, required=True, help="T [s]")
    p.add_argument("--out", required=True, help="CSV file to write")
    p.add_argument("--recover", action="store_true",
                   help="if the robot reports errors before the motion, run "
                        "automatic_error_recovery() instead of giving up")
    a = p.parse_args()
    if not 1 <= a.joint <= 7:
        p.error("--joint must be in 1..7")
    if not a.duration > 0:
        p.error("--duration must be > 0")
    if not 0 < a.port < 65536:
        p.error("--port must be a TCP port")
    return a


def write_csv(path: str, rows) -> None:
    header = ["t"] + [f"q{i}" for i in range(1, 8)] + [f"qc{i}" for i in range(1, 8)]
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(f"{r[0]:.6f}," + ",".join(f"{v:.9f}" for v in r[1:]) + "\n")
    tmp.replace(out)


def report_robot_errors(robot) -> None:
    if robot is None:
        return
    try:
        s = robot.read_once()
    except Exception as e:  # the connection may be gone
        print(f"  (robot state not readable after the error: {e})", file=sys.stderr)
        return
    print(f"  robot_mode: {s.robot_mode.name}", file=sys.stderr)
    print(f"  last_motion_errors: {s.last_motion_errors}", file=sys.stderr)
    print(f"  current_errors: {s.current_errors}", file=sys.stderr)


def main() -> int:
    args = parse_args()
    if args.port != LIBFRANKA_COMMAND_PORT:
        reexec_with_port_shim(args.port)
    import pylibfranka as pf

    j = args.joint - 1
    A, T = args.amplitude, args.duration
    rows = []
    robot = None
    wall0 = time.monotonic()
    try:
        robot = pf.Robot(args.host, pf.RealtimeConfig.kIgnore)
        robot.set_collision_behavior(COLLISION_TORQUE, COLLISION_TORQUE,
                                     COLLISION_FORCE, COLLISION_FORCE)
        robot.set_joint_impedance(JOINT_IMPEDANCE)
        start = robot.read_once()
        if start.current_errors:
            if not args.recover:
                print(f"franka_joint_motion.py: robot has errors before the motion: "
                      f"{start.current_errors} (mode {start.robot_mode.name}); "
                      "--recover runs automatic_error_recovery() first", file=sys.stderr)
                return 1
            print(f"franka_joint_motion.py: recovering from {start.current_errors}")
            robot.automatic_error_recovery()

        control = robot.start_joint_position_control(pf.ControllerMode.JointImpedance)
        wall_motion0 = time.monotonic()
        ms = 0  # robot time in whole milliseconds: a float sum of 0.001 s periods drifts
        t = 0.0
        q0 = None
        min_rate, min_rate_t = 1.0, 0.0
        while True:
            state, period = control.readOnce()
            ms += round(period.to_sec() * 1000.0)
            t = ms / 1000.0
            q = list(state.q)
            if q0 is None:
                q0 = q
            if t > 0.0 and state.control_command_success_rate < min_rate:
                # (the rate reads 0 on the first cycle, before any command)
                min_rate, min_rate_t = state.control_command_success_rate, t
            finished = t >= T
            s = min(t, T)
            qc = list(q0)
            qc[j] += A * (1.0 - math.cos(math.pi * s / T)) / 2.0
            rows.append((t, *q, *qc))
            command = pf.JointPositions(qc)
            if finished:
                command.motion_finished = True
            control.writeOnce(command)
            if finished:
                break
        wall_motion = time.monotonic() - wall_motion0
        del control

        # Settling after the motion (the robot holds q_c under its own controller).
        time.sleep(0.5)
        end = robot.read_once()
    except Exception as e:  # pylibfranka's ControlException, CommandException, NetworkException, ...
        print(f"franka_joint_motion.py: libfranka error: {type(e).__name__}: {e}", file=sys.stderr)
        report_robot_errors(robot)
        if rows:
            write_csv(args.out, rows)
            print(f"franka_joint_motion.py: {len(rows)} cycles up to the error in {args.out}",
                  file=sys.stderr)
        return 1

    write_csv(args.out, rows)
    target = list(q0)
    target[j] += A
    last_err = max(abs(a - b) for a, b in zip(rows[-1][1:8], target))
    end_err = [a - b for a, b in zip(end.q, target)]
    print(f"franka_joint_motion.py: joint {args.joint} by {A} rad in T = {T} s: "
          f"{len(rows)} cycles, robot time {t:.3f} s, wall {wall_motion:.3f} s "
          f"(whole run {time.monotonic() - wall0:.2f} s); "
          f"min control_command_success_rate {min_rate:.2f} (t = {min_rate_t:.3f} s)")
    print(f"  final |q - q_c(T)|max: {last_err:.3e} rad at motion end, "
          f"{max(abs(e) for e in end_err):.3e} rad 0.5 s later "
          f"(joint {args.joint}: {end_err[j]:+.3e} rad); robot_mode {end.robot_mode.name}, "
          f"last_motion_errors {end.last_motion_errors}")
    print(f"  {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
