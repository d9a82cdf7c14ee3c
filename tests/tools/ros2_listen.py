"""Independent ROS 2 client of `strata ros2`: listens for S seconds as a zenoh client of
ENDPOINT and prints one JSON report (or writes it to --out):

    python3 tests/tools/ros2_listen.py --endpoint tcp/127.0.0.1:PORT --robot lwr \
        --seconds S [--domain 0] [--out FILE.json]

- zenoh-ros2-sdk subscribers (rmw_zenoh key expressions, liveliness tokens, the
  transient-local query) on /joint_states, /tf, /wrench, /diagnostics and
  /robot_description (TRANSIENT_LOCAL, depth 1: created at start, so the description must
  already be published and its cache queryable when this starts); their messages as plain
  data under "topics".
- a plain zenoh subscriber on `{domain}/**`: every payload decoded with rosbags' ROS 2
  Jazzy store, every attachment parsed (rmw_zenoh: int64 LE sequence number, int64 LE
  source timestamp ns, one byte 16, the 16-byte publisher GID); under "raw".
- a plain zenoh subscriber on `strata/{robot}/state`, decoded with
  schemas/python/strata_schemas.py; under "strata_states".
- after ~1 s, the SDK's graph discovery (get_topic_names_and_types, get_topic_info
  verbose) and a plain liveliness get on `@ros2_lv/{domain}/**`; under "discovery".

Only findings, no judgement of Strata's values (the Rust tests do that). Message lists are
capped at --max-messages per topic; counts are exact. Non-finite floats are written as
null (JSON has no NaN). Exit status: 0 done, 1 usage or setup error (e.g. message
definitions missing: run tests/tools/install_ros2_msgs.py), 2 cannot connect, 3 the SDK
failed to start, 4 watchdog (it took far longer than asked).
"""
import argparse
import json
import math
import os
import re
import struct
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCHEMAS_PY = HERE.parent.parent / "schemas" / "python"

# zenoh-ros2-sdk imports GitPython, whose import fails without a git executable unless
# told to be quiet; the SDK only needs git for message definitions it lacks, and this
# tool checks beforehand that it lacks none.
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")

TOPICS = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/wrench": "geometry_msgs/msg/WrenchStamped",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/robot_description": "std_msgs/msg/String",
}
TRANSIENT_LOCAL_TOPICS = {"/robot_description"}
# Every definition the five types above need (checked before the SDK may go looking).
NEEDED_MSGS = [
    "builtin_interfaces/msg/Time", "std_msgs/msg/Header", "std_msgs/msg/String",
    "sensor_msgs/msg/JointState", "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/Transform", "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/msg/Wrench", "geometry_msgs/msg/WrenchStamped", "tf2_msgs/msg/TFMessage",
    "diagnostic_msgs/msg/KeyValue", "diagnostic_msgs/msg/DiagnosticStatus",
    "diagnostic_msgs/msg/DiagnosticArray",
]
OWN_NODE = "strata_ros2_listen"
DDS_TYPE = re.compile(r"^([A-Za-z0-9_]+)::(msg|srv)::dds_::([A-Za-z0-9_]+)_$")
HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")


def fail(code, msg):
    print(f"ros2_listen: error: {msg}", file=sys.stderr, flush=True)
    os._exit(code)


# ---------------------------------------------------------------------------
# Plain data


def fnum(x):
    x = float(x)
    return x if math.isfinite(x) else None


def flist(xs):
    return [fnum(x) for x in list(xs)]


def stamp_ns(stamp):
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def plain_joint_state(m):
    return {
        "stamp_ns": stamp_ns(m.header.stamp),
        "frame_id": m.header.frame_id,
        "name": list(m.name),
        "position": flist(m.position),
        "velocity": flist(m.velocity),
        "effort": flist(m.effort),
    }


def plain_tf(m):
    out = []
    for t in m.transforms:
        tr, rot = t.transform.translation, t.transform.rotation
        out.append({
            "stamp_ns": stamp_ns(t.header.stamp),
            "frame_id": t.header.frame_id,
            "child_frame_id": t.child_frame_id,
            "translation": flist([tr.x, tr.y, tr.z]),
            "rotation": flist([rot.x, rot.y, rot.z, rot.w]),
        })
    return out


def plain_wrench(m):
    f, t = m.wrench.force, m.wrench.torque
    return {
        "stamp_ns": stamp_ns(m.header.stamp),
        "frame_id": m.header.frame_id,
        "force": flist([f.x, f.y, f.z]),
        "torque": flist([t.x, t.y, t.z]),
    }


def plain_diagnostics(m):
    return {
        "stamp_ns": stamp_ns(m.header.stamp),
        "statuses": [
            {
                "level": int(s.level),
                "name": s.name,
                "message": s.message,
                "hardware_id": s.hardware_id,
                "values": {kv.key: kv.value for kv in s.values},
            }
            for s in m.status
        ],
    }


def plain_string(m):
    return {"data": m.data}


PLAIN = {
    "sensor_msgs/msg/JointState": plain_joint_state,
    "tf2_msgs/msg/TFMessage": plain_tf,
    "geometry_msgs/msg/WrenchStamped": plain_wrench,
    "diagnostic_msgs/msg/DiagnosticArray": plain_diagnostics,
    "std_msgs/msg/String": plain_string,
}


def parse_attachment(att):
    """(seq, timestamp_ns, gid hex) of an rmw_zenoh attachment, or None if not one."""
    if att is None or len(att) != 33 or att[16] != 16:
        return None
    seq, ts = struct.unpack_from("<qq", att, 0)
    return seq, ts, att[17:33].hex()


def split_data_key(key, domain):
    """(topic, dds type, hash) of `<domain>/<topic…>/<dds type>/<hash>`, or None."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != str(domain):
        return None
    if not DDS_TYPE.match(parts[-2]) or not HASH.match(parts[-1]):
        return None
    return "/" + "/".join(parts[1:-2]), parts[-2], parts[-1]


def ros_type_of(dds):
    pkg, kind, name = DDS_TYPE.match(dds).groups()
    return f"{pkg}/{kind}/{name}"


def to_bytes(zb):
    return None if zb is None else bytes(zb.to_bytes())


# ---------------------------------------------------------------------------
# Collectors (zenoh callbacks run on zenoh's threads: one lock for all)


class Collector:
    def __init__(self, domain, cap):
        self.domain = domain
        self.cap = cap
        self.lock = threading.Lock()
        self.sdk = {t: {"type": ty, "count": 0, "convert_errors": 0, "messages": []}
                    for t, ty in TOPICS.items()}
        self.raw = {}
        self.raw_other_keys = {}
        self.states = {"count": 0, "decode_errors": 0, "first_error": None, "messages": []}
        from rosbags.typesys import Stores, get_typestore
        self.store = get_typestore(Stores.ROS2_JAZZY)

    # SDK subscriber callback (a rosbags message object)
    def sdk_callback(self, topic):
        conv = PLAIN[TOPICS[topic]]
        entry = self.sdk[topic]

        def cb(msg):
            with self.lock:
                entry["count"] += 1
                if len(entry["messages"]) < self.cap:
                    try:
                        entry["messages"].append(conv(msg))
                    except Exception as e:  # noqa: BLE001 - report, never raise into zenoh
                        entry["convert_errors"] += 1
                        entry.setdefault("first_convert_error", repr(e))
        return cb

    def raw_sample(self, sample):
        key = str(sample.key_expr)
        payload = to_bytes(sample.payload) or b""
        att = to_bytes(sample.attachment)
        enc = str(sample.encoding)
        split = split_data_key(key, self.domain)
        with self.lock:
            if split is None:
                self.raw_other_keys[key] = self.raw_other_keys.get(key, 0) + 1
                return
            topic, dds, type_hash = split
            r = self.raw.get(topic)
            if r is None:
                r = self.raw[topic] = {
                    "count": 0, "keys": [], "encodings": [], "decoded": 0, "first_decode_error": None,
                    "attachment_valid": 0, "first_bad_attachment": None, "publishers": {},
                    "seq_violations": 0, "first_seq_violation": None,
                    "hash_matches_jazzy": {}, "payload_bytes_max": 0,
                }
            r["count"] += 1
            r["payload_bytes_max"] = max(r["payload_bytes_max"], len(payload))
            if key not in r["keys"]:
                r["keys"].append(key)
            if enc not in r["encodings"]:
                r["encodings"].append(enc)
            typename = ros_type_of(dds)
            if typename not in r["hash_matches_jazzy"]:
                try:
                    r["hash_matches_jazzy"][typename] = self.store.hash_rihs01(typename) == type_hash
                except Exception:  # noqa: BLE001 - a type the store lacks
                    r["hash_matches_jazzy"][typename] = False
            try:
                self.store.deserialize_cdr(payload, typename)
                r["decoded"] += 1
            except Exception as e:  # noqa: BLE001
                if r["first_decode_error"] is None:
                    r["first_decode_error"] = f"{typename}: {e!r}"
            parsed = parse_attachment(att)
            if parsed is None:
                if r["first_bad_attachment"] is None:
                    r["first_bad_attachment"] = None if att is None else att.hex()
                    r["first_bad_attachment_missing"] = att is None
                return
            r["attachment_valid"] += 1
            seq, ts, gid = parsed
            p = r["publishers"].get(gid)
            if p is None:
                p = r["publishers"][gid] = {"count": 0, "first_seq": seq, "last_seq": seq,
                                            "first_timestamp_ns": ts, "last_timestamp_ns": ts}
            elif seq <= p["last_seq"]:
                r["seq_violations"] += 1
                if r["first_seq_violation"] is None:
                    r["first_seq_violation"] = {"gid": gid, "previous": p["last_seq"], "seq": seq}
            p["count"] += 1
            p["last_seq"] = seq
            p["last_timestamp_ns"] = ts

    def state_sample(self, sample):
        data = to_bytes(sample.payload) or b""
        try:
            s = self._strata.decode(self._strata.State, data)
            rec = {
                "seq": s.seq, "sent_ns": s.sent_ns, "time": fnum(s.time), "q": flist(s.q),
                "qdot": flist(s.qdot), "tau_measured": flist(s.tau_measured),
                "wrench": flist(s.wrench),
                "tool_pose": {"position": flist(s.tool_pose.position),
                              "orientation": flist(s.tool_pose.orientation)},
            }
        except Exception as e:  # noqa: BLE001
            with self.lock:
                self.states["count"] += 1
                self.states["decode_errors"] += 1
                if self.states["first_error"] is None:
                    self.states["first_error"] = repr(e)
            return
        with self.lock:
            self.states["count"] += 1
            if len(self.states["messages"]) < self.cap:
                self.states["messages"].append(rec)

    def report_raw(self):
        out = {}
        for topic, r in self.raw.items():
            out[topic] = dict(r)
            out[topic]["all_decoded"] = r["decoded"] == r["count"]
            out[topic]["all_attachments_valid"] = r["attachment_valid"] == r["count"]
            out[topic]["seq_strictly_increasing"] = r["seq_violations"] == 0
        return out


# ---------------------------------------------------------------------------
# Discovery


def demangle(s):
    return "/" if s in ("", "%") else s.replace("%", "/")


def raw_liveliness(session, domain, timeout):
    keys, nodes = [], []
    for reply in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=timeout):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        keys.append(key)
        p = key.split("/")
        # @ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>
        if len(p) == 9 and p[5] == "NN":
            nodes.append({"zid": p[2], "node_id": p[3], "namespace": demangle(p[7]),
                          "name": demangle(p[8])})
    return sorted(keys), nodes


def sdk_discovery(sdk, domain, timeout):
    topics = sdk.get_topic_names_and_types(domain_id=domain, timeout=timeout)
    publishers, subscribers, nodes = [], [], set()
    for topic, _types in topics:
        info = sdk.get_topic_info(topic, domain_id=domain, timeout=timeout, verbose=True)
        if info is None:
            continue
        for kind, eps, dest in (("pub", info.publishers, publishers),
                                ("sub", info.subscribers, subscribers)):
            for ep in eps:
                dest.append({"topic": info.topic_name, "type": ep.topic_type,
                             "hash": ep.type_hash, "qos": ep.qos, "node": ep.node_name,
                             "namespace": ep.node_namespace})
                if ep.node_name != OWN_NODE:
                    nodes.add((ep.node_namespace, ep.node_name))
    return {
        "topics": [{"topic": t, "types": ty} for t, ty in topics],
        "nodes": [{"namespace": ns, "name": n} for ns, n in sorted(nodes)],
        "publishers": publishers,
        "subscribers": [s for s in subscribers if s["node"] != OWN_NODE],
    }


# ---------------------------------------------------------------------------


def parse_endpoint(ep):
    m = re.match(r"^tcp/(\[[^\]]+\]|[^:/]+):(\d+)$", ep)
    if not m:
        fail(1, f"--endpoint {ep!r}: expected tcp/HOST:PORT")
    return m.group(1).strip("[]"), int(m.group(2))


def plain_config(zenoh, endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--endpoint", required=True, help="tcp/HOST:PORT of a zenoh router")
    ap.add_argument("--robot", default="lwr")
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--out", help="write the JSON report here instead of stdout")
    ap.add_argument("--max-messages", type=int, default=2000, help="per topic (default 2000)")
    ap.add_argument("--discovery-after", type=float, default=1.0, help="seconds (default 1)")
    args = ap.parse_args()
    if not (args.seconds >= 0) or args.domain < 0:
        fail(1, "--seconds and --domain must be non-negative")
    host, port = parse_endpoint(args.endpoint)

    # Never hang: a hard deadline well past what was asked for (the SDK's own queries
    # are bounded at 2 s each, ours below too).
    deadline = max(args.seconds, args.discovery_after) + 30.0

    def watchdog():
        time.sleep(deadline)
        fail(4, f"still running {deadline:.0f} s after start; giving up")
    threading.Thread(target=watchdog, daemon=True).start()

    import zenoh

    sys.path.insert(0, str(SCHEMAS_PY))
    import strata_schemas

    # 1. Plain zenoh session: also the connectivity check (client mode fails at once).
    try:
        plain = zenoh.open(plain_config(zenoh, args.endpoint))
    except Exception as e:  # noqa: BLE001
        fail(2, f"cannot connect to {args.endpoint}: {e}")

    # 2. The SDK: its message definitions must be installed (else it would try git).
    try:
        import zenoh_ros2_sdk as sdk
        from zenoh_ros2_sdk.qos import QosDurability, QosProfile
        from zenoh_ros2_sdk.message_registry import get_registry
    except Exception as e:  # noqa: BLE001
        fail(3, f"zenoh-ros2-sdk does not import: {e!r}")
    msgs_dir = get_registry().messages_dir
    missing = [t for t in NEEDED_MSGS if not (msgs_dir / f"{t}.msg").is_file()]
    if missing:
        fail(1, f"message definitions missing in {msgs_dir}: {', '.join(missing)} "
                "(run tests/tools/install_ros2_msgs.py schemas/ros2)")
    # The SDK's session: its rmw_zenoh-like default config, but a client of the endpoint
    # (its default, a peer with an infinite connect timeout, would wait forever).
    os.environ.pop("ZENOH_SESSION_CONFIG_URI", None)
    os.environ["ZENOH_CONFIG_OVERRIDE"] = (
        f'mode="client";connect/endpoints={json.dumps([args.endpoint])};listen/endpoints=[]'
    )
    try:
        sdk_session = sdk.ZenohSession.get_instance(host, port)
    except Exception as e:  # noqa: BLE001
        fail(3, f"the SDK's session did not open on {args.endpoint}: {e}")

    col = Collector(args.domain, args.max_messages)
    col._strata = strata_schemas
    raw_sub = plain.declare_subscriber(f"{args.domain}/**", col.raw_sample)
    state_sub = plain.declare_subscriber(f"strata/{args.robot}/state", col.state_sample)

    t0 = time.monotonic()
    subs, sdk_keys = [], {}
    try:
        for topic, ty in TOPICS.items():
            qos = (QosProfile(durability=QosDurability.TRANSIENT_LOCAL, history_depth=1)
                   if topic in TRANSIENT_LOCAL_TOPICS else None)
            s = sdk.ROS2Subscriber(topic, ty, col.sdk_callback(topic), node_name=OWN_NODE,
                                   domain_id=args.domain, router_ip=host, router_port=port,
                                   qos=qos)
            subs.append(s)
            sdk_keys[topic] = {"key": s.keyexpr, "qos": s.qos}
    except Exception as e:  # noqa: BLE001
        fail(3, f"the SDK's subscriber did not start: {e!r}")
    started_s = time.monotonic() - t0

    # 3. Discovery after ~1 s.
    time.sleep(max(0.0, args.discovery_after - (time.monotonic() - t0)))
    discovery = {"at_s": round(time.monotonic() - t0, 3)}
    try:
        discovery["sdk"] = sdk_discovery(sdk, args.domain, timeout=1.0)
    except Exception as e:  # noqa: BLE001
        discovery["sdk_error"] = repr(e)
    try:
        discovery["liveliness_keys"], discovery["liveliness_nodes"] = raw_liveliness(
            plain, args.domain, timeout=2.0)
    except Exception as e:  # noqa: BLE001
        discovery["liveliness_error"] = repr(e)

    # 4. Listen for the rest of S seconds.
    time.sleep(max(0.0, args.seconds - (time.monotonic() - t0)))
    with col.lock:
        report = {
            "endpoint": args.endpoint, "robot": args.robot, "domain": args.domain,
            "seconds": args.seconds, "listened_s": round(time.monotonic() - t0, 3),
            "sdk_subscribers_started_s": round(started_s, 3),
            "own": {"node": OWN_NODE, "sdk_zid": sdk_session.session_id,
                    "plain_zid": str(plain.info.zid())},
            "sdk_subscriptions": sdk_keys,
            "topics": col.sdk,
            "raw": col.report_raw(),
            "raw_other_keys": col.raw_other_keys,
            "strata_states": col.states,
            "discovery": discovery,
        }
        text = json.dumps(report, allow_nan=False)
    if args.out:
        tmp = Path(args.out + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(args.out)
    else:
        sys.stdout.write(text + "\n")
    sys.stdout.flush()
    sys.stderr.flush()

    # Tidy up, but never wait on it for long.
    def close():
        for s in subs:
            s.close()
        raw_sub.undeclare()
        state_sub.undeclare()
        sdk_session.close()
        plain.close()
    t = threading.Thread(target=close, daemon=True)
    t.start()
    t.join(3.0)
    os._exit(0)


if __name__ == "__main__":
    main()
