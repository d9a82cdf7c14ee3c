"""Independent check of the ROS 2 side of a strata recording: reads DIR/recording.mcap with
the `mcap` Python package and rosbags and prints JSON:

    python3 tests/tools/read_recording_ros2.py DIR/recording.mcap [--max-messages N]

- every channel with message encoding `cdr` (schema encoding `ros2msg`, schema name like
  `tf2_msgs/msg/TFMessage`): each message decoded with rosbags from the types the file's
  own schema text defines (the main definition, then `====…` / `MSG: pkg/Name` sections,
  as ROS 2 bags store them), not from a built-in store, so the file's schemas are what is
  checked. Per topic: schema name, count, the RIHS01 hash of the file's schema and
  whether it equals ROS 2 Jazzy's, and the decoded messages as plain data (the forms of
  tests/tools/ros2_listen.py; capped at N, default 2000; non-finite floats as null).
- every channel with message encoding `json` whose schema name starts with `foxglove.`:
  count and the first and last message as parsed JSON.
- other channels: topic, encodings, schema name and count only.

Exit status 1, with a message, on a file it cannot read, a schema that does not parse or a
message that does not decode.
"""
import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ros2_listen import PLAIN  # noqa: E402  (plain forms shared with the live listener)


def fail(msg):
    print(f"read_recording_ros2: error: {msg}", file=sys.stderr)
    sys.exit(1)


def generic_plain(v):
    """Plain data of any rosbags message (for types without a form of their own)."""
    if hasattr(v, "__dataclass_fields__"):
        return {k: generic_plain(getattr(v, k)) for k in v.__dataclass_fields__
                if k != "__msgtype__"}
    if hasattr(v, "tolist"):
        return generic_plain(v.tolist())
    if isinstance(v, (list, tuple)):
        return [generic_plain(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, bytes):
        return list(v)
    return v


def schema_store(schema):
    """A rosbags store with exactly the types `schema` (ros2msg) defines."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.EMPTY)
    text = schema.data.decode("utf-8")
    store.register(get_types_from_msg(text, schema.name))
    return store


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path")
    ap.add_argument("--max-messages", type=int, default=2000, help="per topic (default 2000)")
    args = ap.parse_args()

    try:
        from mcap.reader import make_reader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        fail(f"{e} (pip install -r tests/tools/requirements.txt)")
    jazzy = get_typestore(Stores.ROS2_JAZZY)

    ros2, foxglove, other = {}, {}, {}
    stores = {}  # schema id -> store
    try:
        f = open(args.path, "rb")
    except OSError as e:
        fail(f"cannot open {args.path}: {e}")
    try:
        with f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                topic = channel.topic
                enc = channel.message_encoding
                sname = schema.name if schema else ""
                if enc == "cdr":
                    if schema is None or schema.encoding != "ros2msg":
                        fail(f"{topic}: cdr channel with schema encoding "
                             f"{schema.encoding if schema else None!r}, expected 'ros2msg'")
                    store = stores.get(schema.id)
                    if store is None:
                        try:
                            store = stores[schema.id] = schema_store(schema)
                        except Exception as e:  # noqa: BLE001
                            fail(f"{topic}: schema {sname} does not parse: {e}")
                    entry = ros2.get(topic)
                    if entry is None:
                        try:
                            h = store.hash_rihs01(sname)
                            try:
                                matches = h == jazzy.hash_rihs01(sname)
                            except Exception:  # noqa: BLE001 - a type Jazzy lacks
                                matches = False
                        except Exception as e:  # noqa: BLE001
                            h, matches = f"error: {e}", False
                        entry = ros2[topic] = {"schema": sname, "count": 0, "hash": h,
                                               "hash_matches_jazzy": matches, "messages": []}
                    try:
                        msg = store.deserialize_cdr(message.data, sname)
                    except Exception as e:  # noqa: BLE001
                        fail(f"{topic}: message {entry['count']} (log_time {message.log_time}) "
                             f"does not decode as {sname}: {e!r}")
                    entry["count"] += 1
                    if len(entry["messages"]) < args.max_messages:
                        entry["messages"].append(PLAIN.get(sname, generic_plain)(msg))
                elif enc == "json" and sname.startswith("foxglove."):
                    try:
                        value = json.loads(message.data)
                    except ValueError as e:
                        fail(f"{topic}: message is not JSON: {e}")
                    entry = foxglove.setdefault(topic, {"schema": sname, "count": 0,
                                                        "first": value, "last": None})
                    entry["count"] += 1
                    entry["last"] = value
                else:
                    entry = other.setdefault(topic, {
                        "message_encoding": enc, "schema": sname,
                        "schema_encoding": schema.encoding if schema else None, "count": 0})
                    entry["count"] += 1
    except SystemExit:
        raise
    except Exception as e:  # noqa: BLE001 - mcap's errors for a damaged file
        fail(f"cannot read {args.path}: {e!r}")

    print(json.dumps({"ros2": ros2, "foxglove": foxglove, "other": other}, allow_nan=False))


if __name__ == "__main__":
    main()
