#!/usr/bin/env python3
"""A Strata subtask in Python: the weak-joint task of Table VI.

It keeps the static torque of one joint at σ_d (0 by default), as a joint torque task
(Table I) in the one-dimensional subspace S = e_j:

    A = Sᵀ K = K_j e_jᵀ,   σ = K_j (q_v,j − q_j),   η = −K_j q̇_j,
    λ = Λ (σ_d − σ) − η.

It follows "Writing a subtask in any language" in schemas/README.md step by step: K
from the hardware's Model (``strata/{robot}/model``, queried until a reply decodes;
replies that do not are skipped), the liveliness token ``strata/{robot}/alive/task/{id}``
before it subscribes to State (the combiner refuses an id without one), every
State on ``strata/{robot}/state`` answered once on ``strata/{robot}/tasks/{id}`` with
its seq (a repeated State gets the same bytes again: the answer is a function of the
State alone), the publisher settings of realtime or, with ``--lockstep``, lockstep, and
on SIGINT/SIGTERM: stop answering, then withdraw the token. Needs eclipse-zenoh 1.10.2
and this folder's ``strata_schemas``; nothing else.

    python3 schemas/python/weak_joint_task.py --connect tcp/127.0.0.1:7447 --joint 6
"""

import argparse
import json
import math
import os
import signal
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import strata_schemas as ss  # noqa: E402
import zenoh  # noqa: E402


def contribution(state, task_id, priority, joint, stiffness, gain, desired):
    """Eq. 8 for the joint torque task of ``joint`` (0-based) at ``state``."""
    n = len(state.q)
    k = stiffness[joint]
    sigma = k * (state.q_v[joint] - state.q[joint])
    eta = -k * state.qdot[joint]
    error = desired - sigma
    row = [0.0] * n
    row[joint] = k
    return ss.Contribution(
        task_id=task_id,
        priority=priority,
        state_seq=state.seq,
        a=ss.Matrix(1, n, row),
        lambda_=[gain * error - eta],
        error_norm=abs(error),
    )


def first_model(replies, skipped):
    """The first of ``replies`` (payload bytes) that decodes as a Model, or None. Each
    one that does not is counted in ``skipped`` (reason → count) and logged the first
    time its reason comes: anyone can serve the key, so garbage must not end the wait."""
    for data in replies:
        try:
            return ss.decode(ss.Model, data)
        except ss.DecodeError as e:
            reason = str(e)
            if reason not in skipped:
                print(f"weak_joint_task: skipped a Model reply that does not decode: {reason}", file=sys.stderr)
            skipped[reason] = skipped.get(reason, 0) + 1
    return None


def wait_for_model(session, root, timeout):
    """Queries ``{root}/model`` (0.5 s per query, 0.1 s apart) until a reply decodes as a
    Model or ``timeout`` seconds pass (then None, and a line saying why)."""
    skipped = {}
    deadline = time.monotonic() + timeout
    while True:
        # No consolidation: zenoh's default keeps one reply per key, which may be the garbage.
        replies = session.get(f"{root}/model", timeout=0.5, consolidation=zenoh.ConsolidationMode.NONE)
        model = first_model((r.ok.payload.to_bytes() for r in replies if r.ok is not None), skipped)
        if model is not None:
            return model
        if time.monotonic() > deadline:
            if skipped:
                reasons = "; ".join(skipped)
                print(f"weak_joint_task: only undecodable replies on {root}/model within {timeout} s "
                      f"({sum(skipped.values())} replies: {reasons})", file=sys.stderr)
            else:
                print(f"weak_joint_task: no Model on {root}/model within {timeout} s", file=sys.stderr)
            return None
        time.sleep(0.1)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="router endpoint")
    p.add_argument("--robot", default="lwr", help="the {robot} of every key")
    p.add_argument("--id", default="weak_joint", help="task id (key chunk)")
    p.add_argument("--priority", type=int, default=2, help="1 = highest (Table VI: 2)")
    p.add_argument("--joint", type=int, default=6, help="1-based joint number (Table VI: 6)")
    p.add_argument("--gain", type=float, default=1.0, help="Λ (Table VI: 1)")
    p.add_argument("--torque", type=float, default=0.0, help="σ_d in Nm (Table VI: 0)")
    p.add_argument("--lockstep", action="store_true", help="publish without ever dropping (a lockstep set)")
    p.add_argument("--model-timeout", type=float, default=30.0, help="how long to wait for the Model (s)")
    args = p.parse_args(argv)
    if args.priority < 1:
        p.error(f"--priority {args.priority}: 1 is the highest")
    if not (args.gain > 0 and math.isfinite(args.gain)):
        p.error(f"--gain {args.gain} is not a positive number")
    if not args.id or any(c in "/*$?#@" or c.isspace() for c in args.id):
        p.error(f"--id {args.id!r} is not a key chunk (empty, or holds one of / * $ ? # @ or whitespace)")
    return args


def main(argv=None):
    args = parse_args(argv)
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    root = f"strata/{args.robot}"

    model = wait_for_model(session, root, args.model_timeout)
    if model is None:
        return 1
    stiffness = list(model.stiffness)
    joint = args.joint - 1
    if not 0 <= joint < len(stiffness):
        print(f"weak_joint_task: --joint {args.joint} is not a joint of this {len(stiffness)}-joint robot", file=sys.stderr)
        return 2

    # Reliable (zenoh's default), express, real-time priority; Drop in realtime (a late
    # answer is worthless), Block in lockstep (every answer is waited for).
    publisher = session.declare_publisher(
        f"{root}/tasks/{args.id}",
        express=True,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.BLOCK if args.lockstep else zenoh.CongestionControl.DROP,
    )
    # The token before the State subscription, so before the first answer: the combiner
    # refuses the Contributions of an id that holds no token.
    token = session.liveliness().declare_token(f"{root}/alive/task/{args.id}")

    def on_state(sample):
        try:
            state = ss.decode(ss.State, sample.payload.to_bytes())
        except ss.DecodeError as e:
            print(f"weak_joint_task: refused a State: {e}", file=sys.stderr)
            return
        publisher.put(ss.encode(contribution(state, args.id, args.priority, joint, stiffness, args.gain, args.torque)))

    subscriber = session.declare_subscriber(f"{root}/state", on_state)
    print(f"weak_joint_task: joint {args.joint} torque → {args.torque} Nm at priority {args.priority} as {args.id}", file=sys.stderr)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    # Leave: stop answering, then withdraw the token.
    subscriber.undeclare()
    token.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
