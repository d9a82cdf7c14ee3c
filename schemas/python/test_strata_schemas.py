"""Tests for the pure-Python codec against the golden files the Rust codec wrote.

Run from the repository root:  python3 -m unittest discover -s schemas/python -v
"""

import json
import struct
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import strata_schemas as ss  # noqa: E402

GOLDEN = HERE.parent / "golden"


def golden_samples():
    """(name, message class, .json value, .bin bytes) for every golden sample."""
    out = []
    for path in sorted(GOLDEN.glob("*.json")):
        cls = ss.message_type_for_sample(path.stem)
        value = json.loads(path.read_text(encoding="utf-8"))
        out.append((path.stem, cls, value, path.with_suffix(".bin").read_bytes()))
    return out


def small_command():
    return ss.Command(seq=41, q_v=[0.25, -1.5], qdot_v=[0.0, -0.125], combiner_id="main")


class GoldenFiles(unittest.TestCase):
    def test_every_message_type_has_a_golden_sample(self):
        covered = {cls for _, cls, _, _ in golden_samples()}
        self.assertEqual(covered, set(ss.MESSAGE_TYPES.values()))

    def test_every_constraint_kind_is_covered(self):
        kinds = {value["kind"] for _, cls, value, _ in golden_samples() if cls is ss.Constraint}
        self.assertEqual(kinds, {k.name for k in ss.ConstraintKind})

    def test_decoding_bin_gives_json_values(self):
        for name, cls, value, data in golden_samples():
            with self.subTest(name):
                msg = ss.decode(cls, data)
                self.assertEqual(msg, ss.from_json(cls, value))
                self.assertEqual(ss.to_json(msg), value)

    def test_encoding_json_values_gives_bin_bytes(self):
        for name, cls, value, data in golden_samples():
            with self.subTest(name):
                self.assertEqual(ss.encode(ss.from_json(cls, value)), data)

    def test_signed_zero_survives(self):
        # -0.0 == 0.0 in Python, so compare bits: state_initial carries -0.0.
        msg = ss.decode(ss.State, (GOLDEN / "state_initial.bin").read_bytes())
        self.assertEqual(struct.pack("<d", msg.qdot[1]), struct.pack("<d", -0.0))
        self.assertEqual(msg.command_seq, ss.State.NO_COMMAND)
        self.assertEqual(msg.flags, ss.State.HOLD | ss.State.COMMAND_REJECTED)

    def test_command_layout_by_hand(self):
        data = ss.encode(small_command())
        want = (
            struct.pack("<HB", 4, 2)
            + struct.pack("<Q", 41)
            + struct.pack("<Qdd", 2, 0.25, -1.5)
            + struct.pack("<Qdd", 2, 0.0, -0.125)
            + struct.pack("<Q", 4) + b"main"
        )
        self.assertEqual(data, want)
        self.assertEqual(data, (GOLDEN / "command.bin").read_bytes())


class DecodeErrors(unittest.TestCase):
    def assertReason(self, reason, cls, data):
        with self.assertRaises(ss.DecodeError) as ctx:
            ss.decode(cls, data)
        self.assertEqual(ctx.exception.reason, reason, str(ctx.exception))
        return str(ctx.exception)

    def test_every_truncation(self):
        for name, cls, _, data in golden_samples():
            for n in range(len(data)):
                with self.subTest(name=name, cut=n):
                    want = "missing_header" if n < ss.HEADER_LEN else "truncated"
                    self.assertReason(want, cls, data[:n])

    def test_wrong_kind(self):
        data = ss.encode(small_command())
        msg = self.assertReason("wrong_kind", ss.State, data)
        self.assertIn("Command", msg)
        self.assertIn("State", msg)
        self.assertReason("wrong_kind", ss.Command, data[:2] + b"\x09" + data[3:])

    def test_wrong_version(self):
        data = ss.encode(small_command())
        # Version 1 (before TaskStatus.projected_rank), 2 (before State.sent_ns and
        # Command.combiner_id) and 3 (before Constraint.flags) are refused.
        msg = self.assertReason("wrong_version", ss.Command, b"\x01\x00" + data[2:])
        self.assertIn("schema version 1, expected 4", msg)
        msg = self.assertReason("wrong_version", ss.Command, b"\x02\x00" + data[2:])
        self.assertIn("schema version 2, expected 4", msg)
        msg = self.assertReason("wrong_version", ss.Command, b"\x03\x00" + data[2:])
        self.assertIn("schema version 3, expected 4", msg)

    def test_trailing_bytes(self):
        data = ss.encode(small_command())
        msg = self.assertReason("trailing_bytes", ss.Command, data + b"\x00")
        self.assertIn("1 trailing", msg)

    def test_over_long_sequence_prefix(self):
        head = ss.encode(small_command())[:11]
        for n in ((1 << 64) - 1, 1 << 40, ss.MAX_SEQ_LEN + 1):
            with self.subTest(prefix=n):
                self.assertReason("too_long", ss.Command, head + struct.pack("<Q", n))
        # Inside the limit but past the end: truncated, like the Rust decoder.
        self.assertReason("truncated", ss.Command, head + struct.pack("<Q", ss.MAX_SEQ_LEN))

    def test_over_long_string_prefix(self):
        data = struct.pack("<HBQ", ss.SCHEMA_VERSION, int(ss.Kind.Model), 1 << 40) + b"lwr"
        self.assertReason("too_long", ss.Model, data)

    def test_length_past_the_end_within_the_limit_is_truncated(self):
        # The string's 8-byte length prefix counts towards the limit: up to
        # MAX_BODY_BYTES - 8 the length is within it and, with 3 bytes left,
        # truncated; one more is too_long, the payload being just as short.
        def model(n):
            return struct.pack("<HBQ", ss.SCHEMA_VERSION, int(ss.Kind.Model), n) + b"lwr"
        for n in (4, 1000, ss.MAX_BODY_BYTES - 8):
            with self.subTest(length=n):
                self.assertReason("truncated", ss.Model, model(n))
        for n in (ss.MAX_BODY_BYTES - 7, ss.MAX_BODY_BYTES, (1 << 64) - 1):
            with self.subTest(length=n):
                self.assertReason("too_long", ss.Model, model(n))

    def test_invalid_utf8(self):
        model = ss.decode(ss.Model, (GOLDEN / "model.bin").read_bytes())
        data = bytearray(ss.encode(model))
        data[ss.HEADER_LEN + 8 + 1] = 0xFF  # inside "lwr"
        self.assertReason("invalid_utf8", ss.Model, bytes(data))

    def test_unknown_enum_index(self):
        c = ss.decode(ss.Constraint, (GOLDEN / "constraint_unknown.bin").read_bytes())
        data = bytearray(ss.encode(c))
        at = ss.HEADER_LEN + 8 + 8  # after seq and the empty estimator_id
        data[at] = 3
        msg = self.assertReason("malformed", ss.Constraint, bytes(data))
        self.assertIn("3", msg)

    def test_not_a_message_type(self):
        with self.assertRaises(TypeError):
            ss.decode(ss.Pose, b"\x02\x00\x01")
        with self.assertRaises(TypeError):
            ss.encode(ss.Pose.identity())


class EncodeErrors(unittest.TestCase):
    def test_values_must_fit(self):
        bad = [
            ss.Command(seq=-1, q_v=[], qdot_v=[], combiner_id="main"),
            ss.Command(seq=1 << 64, q_v=[], qdot_v=[], combiner_id="main"),
            ss.Command(seq=1, q_v=["x"], qdot_v=[], combiner_id="main"),
            ss.Command(seq=True, q_v=[], qdot_v=[], combiner_id="main"),
            ss.Command(seq=1, q_v=[], qdot_v=[], combiner_id=None),
            ss.Truth(seq=0, time=0.0, tool_pose=ss.Pose([0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
                     contacts=[], objects=[]),
        ]
        for msg in bad:
            with self.subTest(msg=msg):
                with self.assertRaises(ss.EncodeError):
                    ss.encode(msg)

    def test_from_json_is_strict(self):
        with self.assertRaises(ss.EncodeError):
            ss.from_json(ss.Command, {"seq": 1, "q_v": [], "qdot_v": []})
        with self.assertRaises(ss.EncodeError):
            ss.from_json(ss.Command, {"seq": 1, "q_v": [], "qdot_v": [], "combiner_id": "main", "extra": 0})


class Robustness(unittest.TestCase):
    def test_random_bytes_raise_only_decode_error(self):
        import random

        rng = random.Random(1234)
        for _ in range(3000):
            body = bytes(rng.getrandbits(8) for _ in range(rng.randrange(120)))
            data = struct.pack("<HB", ss.SCHEMA_VERSION, rng.randrange(1, 8)) + body
            for cls in ss.MESSAGE_TYPES.values():
                try:
                    msg = ss.decode(cls, data)
                except ss.DecodeError:
                    continue
                self.assertEqual(ss.encode(msg), data)


class CommandLine(unittest.TestCase):
    def test_encode_samples_writes_golden_bytes(self):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run(
                [sys.executable, str(HERE / "strata_schemas.py"), "encode-samples", tmp],
                check=True, capture_output=True,
            )
            for name, _, _, data in golden_samples():
                with self.subTest(name):
                    self.assertEqual((Path(tmp) / (name + ".bin")).read_bytes(), data)

    def test_decode_prints_json(self):
        out = subprocess.run(
            [sys.executable, str(HERE / "strata_schemas.py"), "decode", str(GOLDEN / "command.bin")],
            check=True, capture_output=True, text=True,
        ).stdout
        self.assertEqual(json.loads(out), json.loads((GOLDEN / "command.json").read_text()))


if __name__ == "__main__":
    unittest.main()
