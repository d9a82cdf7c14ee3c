"""Pure-Python codec for Strata's wire format (schema version 4).

Standard library only; Python 3.9+. This module is an independent
implementation of the byte-level spec in ``schemas/README.md``; the tests
check it byte for byte against the golden files written by the Rust codec.

Usage::

    import strata_schemas as ss

    cmd = ss.Command(seq=7, q_v=[0.1, -0.2], qdot_v=[0.0, 0.5], combiner_id="main")
    data = ss.encode(cmd)                # bytes, header included
    back = ss.decode(ss.Command, data)   # strict: raises ss.DecodeError
    assert back == cmd

Command line::

    python3 strata_schemas.py encode-samples DIR [--golden GOLDEN_DIR]
        Build every sample from the golden .json files and write the
        Python-encoded <name>.bin files to DIR.
    python3 strata_schemas.py decode FILE
        Print the message in FILE (kind taken from its header) as JSON.
"""

import argparse
import dataclasses
import enum
import json
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Dict, List, Type, TypeVar

__all__ = [
    "SCHEMA_VERSION", "HEADER_LEN", "MAX_BODY_BYTES", "Kind", "ConstraintKind",
    "Matrix", "Pose", "State", "Command", "Contribution", "Constraint", "TaskStatus",
    "Rejection", "Status", "ContactTruth", "ObjectJointTruth", "Truth", "Model",
    "TaskError", "TaskErrors", "MESSAGE_TYPES", "DecodeError", "EncodeError", "encode", "decode", "peek_kind",
    "from_json", "to_json",
]

#: Version of the wire format; the first two bytes (u16 LE) of every payload.
SCHEMA_VERSION = 4
#: Header bytes in front of every body: u16 version, u8 kind.
HEADER_LEN = 3
#: The most body bytes a decoder accounts for; larger lengths are refused.
MAX_BODY_BYTES = 64 * 1024 * 1024
#: Longest possible sequence: every element takes at least 8 bytes.
MAX_SEQ_LEN = MAX_BODY_BYTES // 8


class Kind(enum.IntEnum):
    """Which message a payload carries: the header's third byte."""

    State = 1
    Command = 2
    Contribution = 3
    Constraint = 4
    Status = 5
    Truth = 6
    Model = 7
    TaskErrors = 8


class ConstraintKind(enum.IntEnum):
    """Constraint kind; on the wire a u32 variant index, in JSON its name."""

    Unknown = 0
    Prismatic = 1
    Revolute = 2


class DecodeError(ValueError):
    """A payload was refused.

    ``reason`` is one of ``missing_header``, ``wrong_version``, ``wrong_kind``,
    ``truncated``, ``trailing_bytes``, ``too_long``, ``invalid_utf8``,
    ``malformed`` (the same cases as the Rust ``DecodeError`` variants).
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class EncodeError(ValueError):
    """A value does not fit its wire type (wrong type, range or length)."""


# ---------------------------------------------------------------------------
# Field codecs. Each knows how to write a value, read it back from a _Reader,
# and convert from/to the serde_json representation used by the golden files.


class _Reader:
    """Cursor over a payload that enforces the size limit and the end."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = HEADER_LEN

    def take(self, n: int, what: str) -> bytes:
        # Limit before end, as the Rust decoder does: a huge length is
        # "too long" even when the payload is also too short for it.
        if self.pos - HEADER_LEN + n > MAX_BODY_BYTES:
            raise DecodeError(
                "too_long",
                f"{what}: {n} bytes at offset {self.pos} exceed the "
                f"{MAX_BODY_BYTES}-byte decode limit",
            )
        left = len(self.data) - self.pos
        if left < n:
            raise DecodeError(
                "truncated",
                f"truncated: {what} needs {n} bytes at offset {self.pos}, {left} left",
            )
        chunk = self.data[self.pos:self.pos + n]
        self.pos += n
        return chunk


class _Codec:
    def write(self, value: Any, out: bytearray, path: str) -> None:
        raise NotImplementedError

    def read(self, r: _Reader, path: str) -> Any:
        raise NotImplementedError

    def from_json(self, value: Any, path: str) -> Any:
        raise NotImplementedError

    def to_json(self, value: Any) -> Any:
        raise NotImplementedError


class _Int(_Codec):
    def __init__(self, fmt: str, bits: int) -> None:
        self.st = struct.Struct("<" + fmt)
        self.max = (1 << bits) - 1
        self.name = f"u{bits}"

    def check(self, value: Any, path: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise EncodeError(f"{path}: expected an integer ({self.name}), got {value!r}")
        if not 0 <= value <= self.max:
            raise EncodeError(f"{path}: {value} is out of range for {self.name}")
        return value

    def write(self, value: Any, out: bytearray, path: str) -> None:
        out += self.st.pack(self.check(value, path))

    def read(self, r: _Reader, path: str) -> int:
        return self.st.unpack(r.take(self.st.size, path))[0]

    def from_json(self, value: Any, path: str) -> int:
        return self.check(value, path)

    def to_json(self, value: Any) -> Any:
        return value


class _F64(_Codec):
    st = struct.Struct("<d")

    def check(self, value: Any, path: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise EncodeError(f"{path}: expected a number (f64), got {value!r}")
        return float(value)

    def write(self, value: Any, out: bytearray, path: str) -> None:
        out += self.st.pack(self.check(value, path))

    def read(self, r: _Reader, path: str) -> float:
        return self.st.unpack(r.take(8, path))[0]

    def from_json(self, value: Any, path: str) -> float:
        return self.check(value, path)

    def to_json(self, value: Any) -> Any:
        return value


_U8 = _Int("B", 8)
_U16 = _Int("H", 16)
_U32 = _Int("I", 32)
_U64 = _Int("Q", 64)
_F = _F64()


class _Str(_Codec):
    def write(self, value: Any, out: bytearray, path: str) -> None:
        if not isinstance(value, str):
            raise EncodeError(f"{path}: expected a str, got {value!r}")
        try:
            raw = value.encode("utf-8")
        except UnicodeEncodeError as e:
            raise EncodeError(f"{path}: not encodable as UTF-8 ({e})") from None
        out += _U64.st.pack(len(raw))
        out += raw

    def read(self, r: _Reader, path: str) -> str:
        n = _U64.read(r, path + " length")
        raw = r.take(n, path)
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError(
                "invalid_utf8",
                f"{path}: not valid UTF-8 (bad byte after {e.start} valid bytes)",
            ) from None

    def from_json(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise EncodeError(f"{path}: expected a str, got {value!r}")
        return value

    def to_json(self, value: Any) -> Any:
        return value


_S = _Str()


class _Seq(_Codec):
    """Vec<T>: u64 element count, then the elements."""

    def __init__(self, inner: _Codec) -> None:
        self.inner = inner

    def items(self, value: Any, path: str) -> List[Any]:
        if not isinstance(value, (list, tuple)):
            raise EncodeError(f"{path}: expected a list, got {value!r}")
        return list(value)

    def write(self, value: Any, out: bytearray, path: str) -> None:
        items = self.items(value, path)
        out += _U64.st.pack(len(items))
        for i, x in enumerate(items):
            self.inner.write(x, out, f"{path}[{i}]")

    def read(self, r: _Reader, path: str) -> List[Any]:
        at = r.pos
        n = _U64.read(r, path + " length")
        if n > MAX_SEQ_LEN:
            raise DecodeError(
                "too_long",
                f"{path}: length prefix {n} at offset {at} exceeds the "
                f"{MAX_BODY_BYTES}-byte decode limit",
            )
        return [self.inner.read(r, f"{path}[{i}]") for i in range(n)]

    def from_json(self, value: Any, path: str) -> List[Any]:
        items = self.items(value, path)
        return [self.inner.from_json(x, f"{path}[{i}]") for i, x in enumerate(items)]

    def to_json(self, value: Any) -> Any:
        return [self.inner.to_json(x) for x in value]


class _Array(_Seq):
    """[T; N]: exactly N elements, no prefix."""

    def __init__(self, inner: _Codec, n: int) -> None:
        super().__init__(inner)
        self.n = n

    def items(self, value: Any, path: str) -> List[Any]:
        items = super().items(value, path)
        if len(items) != self.n:
            raise EncodeError(f"{path}: expected exactly {self.n} elements, got {len(items)}")
        return items

    def write(self, value: Any, out: bytearray, path: str) -> None:
        for i, x in enumerate(self.items(value, path)):
            self.inner.write(x, out, f"{path}[{i}]")

    def read(self, r: _Reader, path: str) -> List[Any]:
        return [self.inner.read(r, f"{path}[{i}]") for i in range(self.n)]


class _Enum(_Codec):
    """Unit-only enum: u32 variant index; JSON uses the variant name."""

    def __init__(self, cls: Type[enum.IntEnum]) -> None:
        self.cls = cls

    def write(self, value: Any, out: bytearray, path: str) -> None:
        if not isinstance(value, self.cls):
            raise EncodeError(f"{path}: expected a {self.cls.__name__}, got {value!r}")
        out += _U32.st.pack(int(value))

    def read(self, r: _Reader, path: str) -> Any:
        at = r.pos
        index = _U32.read(r, path)
        try:
            return self.cls(index)
        except ValueError:
            last = max(int(m) for m in self.cls)
            raise DecodeError(
                "malformed",
                f"{path}: variant index {index} at offset {at} is not a "
                f"{self.cls.__name__} (0..={last})",
            ) from None

    def from_json(self, value: Any, path: str) -> Any:
        try:
            return self.cls[value]
        except (KeyError, TypeError):
            names = ", ".join(m.name for m in self.cls)
            raise EncodeError(f"{path}: {value!r} is not one of {names}") from None

    def to_json(self, value: Any) -> Any:
        return value.name


class _Struct(_Codec):
    """A dataclass: its fields in declaration order, nothing in between.

    A field's JSON name is its Python name unless its metadata says otherwise
    (``Contribution.lambda_`` is ``lambda`` in JSON, as in Rust).
    """

    def __init__(self, cls: type) -> None:
        self.cls = cls
        # (python name, JSON name, codec) per field, in wire order.
        self.fields = [
            (f.name, f.metadata.get("json", f.name), f.metadata["wire"])
            for f in dataclasses.fields(cls)
        ]

    def write(self, value: Any, out: bytearray, path: str) -> None:
        if not isinstance(value, self.cls):
            raise EncodeError(f"{path}: expected a {self.cls.__name__}, got {value!r}")
        for name, _, codec in self.fields:
            codec.write(getattr(value, name), out, f"{path}.{name}")

    def read(self, r: _Reader, path: str) -> Any:
        return self.cls(
            **{name: codec.read(r, f"{path}.{name}") for name, _, codec in self.fields}
        )

    def from_json(self, value: Any, path: str) -> Any:
        if not isinstance(value, dict):
            raise EncodeError(f"{path}: expected an object, got {value!r}")
        names = [key for _, key, _ in self.fields]
        extra = sorted(set(value) - set(names))
        missing = [n for n in names if n not in value]
        if extra or missing:
            raise EncodeError(f"{path}: missing fields {missing}, unknown fields {extra}")
        return self.cls(**{
            name: codec.from_json(value[key], f"{path}.{key}")
            for name, key, codec in self.fields
        })

    def to_json(self, value: Any) -> Any:
        return {key: codec.to_json(getattr(value, name)) for name, key, codec in self.fields}


def _w(codec: _Codec) -> Any:
    """Declares a dataclass field with its wire codec."""
    return field(metadata={"wire": codec})


# ---------------------------------------------------------------------------
# Message types. Field order is wire order; see schemas/README.md.


@dataclass
class Matrix:
    """Dense f64 matrix, row-major: (r, c) is ``data[r * cols + c]``."""

    rows: int = _w(_U32)
    cols: int = _w(_U32)
    data: List[float] = _w(_Seq(_F))

    @classmethod
    def zeros(cls, rows: int, cols: int) -> "Matrix":
        """A rows × cols matrix of zeros."""
        return cls(rows, cols, [0.0] * (rows * cols))

    def get(self, r: int, c: int) -> float:
        """Element (r, c); IndexError when out of range."""
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            raise IndexError(f"({r}, {c}) outside {self.rows}×{self.cols}")
        return self.data[r * self.cols + c]


@dataclass
class Pose:
    """Position (m, world) and unit quaternion orientation [x, y, z, w]."""

    position: List[float] = _w(_Array(_F, 3))
    orientation: List[float] = _w(_Array(_F, 4))

    @classmethod
    def identity(cls) -> "Pose":
        """At the origin, not rotated."""
        return cls([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])


_POSE = _Struct(Pose)
_MATRIX = _Struct(Matrix)


@dataclass
class State:
    """Robot state at one hardware tick (``strata/{robot}/state``)."""

    KIND: ClassVar[Kind] = Kind.State
    #: command_seq before any Command was applied.
    NO_COMMAND: ClassVar[int] = (1 << 64) - 1
    #: Flag bits.
    HOLD: ClassVar[int] = 1
    COMMAND_REJECTED: ClassVar[int] = 2
    TORQUE_SATURATED: ClassVar[int] = 4
    AT_JOINT_LIMIT: ClassVar[int] = 8
    SETPOINT_LIMITED: ClassVar[int] = 16
    REFLEX: ClassVar[int] = 32
    LINK_DEGRADED: ClassVar[int] = 64
    ENERGY_LIMITED: ClassVar[int] = 128

    seq: int = _w(_U64)
    time: float = _w(_F)
    command_seq: int = _w(_U64)
    q: List[float] = _w(_Seq(_F))
    qdot: List[float] = _w(_Seq(_F))
    q_v: List[float] = _w(_Seq(_F))
    tau_measured: List[float] = _w(_Seq(_F))
    wrench: List[float] = _w(_Array(_F, 6))
    tool_pose: Pose = _w(_POSE)
    tool_pose_virtual: Pose = _w(_POSE)
    jacobian: Matrix = _w(_MATRIX)
    jacobian_virtual: Matrix = _w(_MATRIX)
    flags: int = _w(_U32)
    sent_ns: int = _w(_U64)


@dataclass
class Command:
    """The combiner's answer to one State (``strata/{robot}/command``)."""

    KIND: ClassVar[Kind] = Kind.Command

    seq: int = _w(_U64)
    q_v: List[float] = _w(_Seq(_F))
    qdot_v: List[float] = _w(_Seq(_F))
    combiner_id: str = _w(_S)


@dataclass
class Contribution:
    """One subtask's rows A q̇_v = λ (``strata/{robot}/tasks/{task_id}``)."""

    KIND: ClassVar[Kind] = Kind.Contribution

    task_id: str = _w(_S)
    priority: int = _w(_U32)
    state_seq: int = _w(_U64)
    a: Matrix = _w(_MATRIX)
    lambda_: List[float] = field(metadata={"wire": _Seq(_F), "json": "lambda"})
    error_norm: float = _w(_F)


@dataclass
class Constraint:
    """An estimated motion constraint (``strata/{robot}/constraint/{id}``)."""

    KIND: ClassVar[Kind] = Kind.Constraint

    seq: int = _w(_U64)
    estimator_id: str = _w(_S)
    kind: ConstraintKind = _w(_Enum(ConstraintKind))
    direction: List[float] = _w(_Array(_F, 3))
    confidence: float = _w(_F)
    axis_point: List[float] = _w(_Array(_F, 3))
    axis_direction: List[float] = _w(_Array(_F, 3))
    radius: float = _w(_F)
    flags: int = _w(_U32)

    AT_END: ClassVar[int] = 1


@dataclass
class TaskStatus:
    """One active task in a Status."""

    task_id: str = _w(_S)
    priority: int = _w(_U32)
    rows: int = _w(_U32)
    projected_rank: int = _w(_U32)
    age_cycles: int = _w(_U32)
    residual: float = _w(_F)
    error_norm: float = _w(_F)


@dataclass
class Rejection:
    """Refused inputs of one task, in a Status."""

    task_id: str = _w(_S)
    reason: str = _w(_S)
    count: int = _w(_U64)


@dataclass
class Status:
    """Combiner diagnostics (``strata/{robot}/status``)."""

    KIND: ClassVar[Kind] = Kind.Status

    seq: int = _w(_U64)
    cycles: int = _w(_U64)
    latency_ns: int = _w(_U64)
    compute_ns: int = _w(_U64)
    deadline_misses: int = _w(_U64)
    tasks: List[TaskStatus] = _w(_Seq(_Struct(TaskStatus)))
    rejected_total: int = _w(_U64)
    rejected: List[Rejection] = _w(_Seq(_Struct(Rejection)))


@dataclass
class ContactTruth:
    """Contact wrench on one object (world frame), in a Truth."""

    object: str = _w(_S)
    force: List[float] = _w(_Array(_F, 3))
    torque: List[float] = _w(_Array(_F, 3))


@dataclass
class ObjectJointTruth:
    """Joint coordinate of one articulated object, in a Truth."""

    object: str = _w(_S)
    position: float = _w(_F)
    velocity: float = _w(_F)


@dataclass
class Truth:
    """Simulator ground truth (``strata/{robot}/truth``), evaluation only."""

    KIND: ClassVar[Kind] = Kind.Truth

    seq: int = _w(_U64)
    time: float = _w(_F)
    tool_pose: Pose = _w(_POSE)
    contacts: List[ContactTruth] = _w(_Seq(_Struct(ContactTruth)))
    objects: List[ObjectJointTruth] = _w(_Seq(_Struct(ObjectJointTruth)))


@dataclass
class Model:
    """Robot description (``strata/{robot}/model`` queryable)."""

    KIND: ClassVar[Kind] = Kind.Model

    robot: str = _w(_S)
    urdf: str = _w(_S)
    base_link: str = _w(_S)
    tool_link: str = _w(_S)
    joint_names: List[str] = _w(_Seq(_S))
    base_pose: Pose = _w(_POSE)
    stiffness: List[float] = _w(_Seq(_F))
    damping: List[float] = _w(_Seq(_F))
    rate_hz: float = _w(_F)


@dataclass
class TaskError:
    """One contribution the combiner combined, in a TaskErrors: ``task`` indexes
    ``TaskErrors.task_ids``."""

    task: int = _w(_U32)
    priority: int = _w(_U32)
    state_seq: int = _w(_U64)
    error_norm: float = _w(_F)


@dataclass
class TaskErrors:
    """The tasks' error norms as combined (``strata/{robot}/task_errors``)."""

    KIND: ClassVar[Kind] = Kind.TaskErrors

    seq: int = _w(_U64)
    combiner_id: str = _w(_S)
    task_ids: List[str] = _w(_Seq(_S))
    entries: List[TaskError] = _w(_Seq(_Struct(TaskError)))


#: The eight top-level message types by kind.
MESSAGE_TYPES: Dict[Kind, type] = {
    cls.KIND: cls for cls in (State, Command, Contribution, Constraint, Status, Truth, Model, TaskErrors)
}

M = TypeVar("M")


def _message_codec(cls: type) -> _Struct:
    if getattr(cls, "KIND", None) not in MESSAGE_TYPES or MESSAGE_TYPES[cls.KIND] is not cls:
        raise TypeError(f"{cls!r} is not a top-level Strata message type")
    return _Struct(cls)


def encode(msg: Any) -> bytes:
    """Header + body of ``msg``. Raises EncodeError if a value does not fit."""
    codec = _message_codec(type(msg))
    out = bytearray(_U16.st.pack(SCHEMA_VERSION))
    out += _U8.st.pack(msg.KIND)
    codec.write(msg, out, type(msg).__name__)
    return bytes(out)


def peek_kind(data: bytes) -> Kind:
    """The kind in a payload's header, after checking length and version."""
    data = bytes(data)
    if len(data) < HEADER_LEN:
        raise DecodeError(
            "missing_header",
            f"payload of {len(data)} bytes is shorter than the {HEADER_LEN}-byte header",
        )
    version = _U16.st.unpack_from(data, 0)[0]
    if version != SCHEMA_VERSION:
        raise DecodeError("wrong_version", f"schema version {version}, expected {SCHEMA_VERSION}")
    try:
        return Kind(data[2])
    except ValueError:
        raise DecodeError("wrong_kind", f"kind byte {data[2]} is not a known kind") from None


def decode(kind_class: Type[M], data: bytes) -> M:
    """Decodes exactly one ``kind_class`` message from ``data``, strictly.

    Raises DecodeError (see its ``reason``) on a wrong version or kind, a
    truncated body, trailing bytes, a length over the limit, invalid UTF-8 or
    an unknown enum index.
    """
    codec = _message_codec(kind_class)
    data = bytes(data)
    expected = kind_class.KIND  # type: ignore[attr-defined]
    try:
        kind = peek_kind(data)
    except DecodeError as e:
        if e.reason != "wrong_kind":
            raise
        raise DecodeError(
            "wrong_kind", f"kind byte {data[2]} is not a known kind, expected {expected.name}"
        ) from None
    if kind != expected:
        raise DecodeError(
            "wrong_kind", f"payload is a {kind.name} ({int(kind)}), expected {expected.name}"
        )
    r = _Reader(data)
    msg = codec.read(r, kind_class.__name__)
    if r.pos != len(data):
        raise DecodeError(
            "trailing_bytes", f"{len(data) - r.pos} trailing bytes after a complete message"
        )
    return msg


def from_json(kind_class: Type[M], value: Any) -> M:
    """Builds a message from its serde_json representation (as in golden/*.json)."""
    return _message_codec(kind_class).from_json(value, kind_class.__name__)


def to_json(msg: Any) -> Any:
    """The serde_json representation of ``msg`` (dicts, lists, numbers, str)."""
    return _message_codec(type(msg)).to_json(msg)


# ---------------------------------------------------------------------------
# Command line


def _default_golden_dir() -> Path:
    return Path(__file__).resolve().parent.parent / "golden"


def _snake(name: str) -> str:
    return "".join("_" + c.lower() if c.isupper() and i else c.lower() for i, c in enumerate(name))


def message_type_for_sample(name: str) -> type:
    """The message type of golden sample ``name``: the type's name in snake case,
    alone or followed by ``_`` and a variant, e.g. ``constraint_revolute`` →
    Constraint, ``task_errors`` → TaskErrors."""
    # The longest match: a type's snake name may be a prefix of another's.
    matches = [cls for cls in MESSAGE_TYPES.values() if name == _snake(cls.__name__) or name.startswith(_snake(cls.__name__) + "_")]
    if not matches:
        raise ValueError(f"sample {name!r}: no message type's snake-case name begins it")
    return max(matches, key=lambda cls: len(cls.__name__))


def _encode_samples(out_dir: Path, golden_dir: Path) -> int:
    files = sorted(golden_dir.glob("*.json"))
    if not files:
        raise SystemExit(f"no .json files in {golden_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    for path in files:
        cls = message_type_for_sample(path.stem)
        msg = from_json(cls, json.loads(path.read_text(encoding="utf-8")))
        (out_dir / (path.stem + ".bin")).write_bytes(encode(msg))
    return len(files)


def main(argv: Any = None) -> int:
    """Command-line entry point; see the module docstring."""
    parser = argparse.ArgumentParser(prog="strata_schemas.py", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    enc = sub.add_parser("encode-samples", help="encode the golden .json samples into DIR")
    enc.add_argument("dir", type=Path)
    enc.add_argument("--golden", type=Path, default=_default_golden_dir(),
                     help="directory of <name>.json samples (default: schemas/golden)")
    dec = sub.add_parser("decode", help="print a payload file as JSON")
    dec.add_argument("file", type=Path)
    args = parser.parse_args(argv)

    if args.command == "encode-samples":
        n = _encode_samples(args.dir, args.golden)
        print(f"wrote {n} samples to {args.dir}", file=sys.stderr)
        return 0
    data = args.file.read_bytes()
    try:
        msg = decode(MESSAGE_TYPES[peek_kind(data)], data)
    except DecodeError as e:
        print(f"{args.file}: {e}", file=sys.stderr)
        return 1
    # allow_nan: a received message may carry NaN, which the codec accepts.
    print(json.dumps(to_json(msg), indent=2, ensure_ascii=False, allow_nan=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
