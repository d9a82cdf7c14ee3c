//! The one codec pair. Everything that knows about bincode lives in this file,
//! so that swapping the body encoding means changing only this file (and
//! bumping `SCHEMA_VERSION`).

use std::fmt;
use std::marker::PhantomData;

use bincode::config::{Configuration, Fixint, Limit, LittleEndian, NoLimit};
use serde::de::{Deserialize, Deserializer, SeqAccess, Visitor};

use crate::{Kind, Message, SCHEMA_VERSION};

/// Bytes of the header in front of every body: `u16` version, `u8` kind.
pub const HEADER_LEN: usize = 3;

/// The most body bytes [`decode`] will account for (64 MiB). A length prefix
/// that claims more is refused before anything is allocated for it.
pub const MAX_BODY_BYTES: usize = 64 * 1024 * 1024;

/// Every element of every sequence in these messages takes at least 8 bytes on
/// the wire (an `f64`, or a string's `u64` length prefix, which also starts
/// every struct that appears in a `Vec`), so no valid sequence is longer than this.
/// A future `Vec` of smaller elements (`u8`, `u32`) needs this revisited.
const MAX_SEQ_LEN: usize = MAX_BODY_BYTES / 8;

/// Cap on what a sequence pre-allocates from its (untrusted) prefix; it grows
/// as elements really arrive.
const MAX_PREALLOC_BYTES: usize = 64 * 1024;

/// Marker text that [`bounded_vec`] puts into its serde error, so that
/// [`from_bincode`] can recognise it: bincode carries custom serde errors only
/// as strings.
const SEQ_TOO_LONG: &str = "strata: sequence length prefix ";

/// The body layout: bincode's `legacy` configuration, i.e. little-endian,
/// fixed-width integers (`usize` lengths as `u64`), `u32` variant indices.
/// It is byte-for-byte `standard().with_fixed_int_encoding()`; the unit tests
/// below pin the exact bytes.
fn encode_config() -> Configuration<LittleEndian, Fixint, NoLimit> {
    bincode::config::legacy()
}

/// The same layout with the size limit on; the limit changes no bytes.
fn decode_config() -> Configuration<LittleEndian, Fixint, Limit<MAX_BODY_BYTES>> {
    bincode::config::legacy().with_limit::<MAX_BODY_BYTES>()
}

/// Why [`decode`] refused a payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// The payload is shorter than the 3-byte header.
    MissingHeader {
        /// Length of the payload.
        len: usize,
    },
    /// The header's schema version is not [`SCHEMA_VERSION`].
    WrongVersion {
        /// Version in the payload.
        found: u16,
        /// The version this build speaks.
        expected: u16,
    },
    /// The header's kind byte is not the kind that was asked for.
    WrongKind {
        /// Kind byte in the payload (possibly not a kind at all).
        found: u8,
        /// The kind asked for.
        expected: Kind,
    },
    /// The body ended before the message was complete (including a length
    /// prefix that points past the end of the payload).
    Truncated {
        /// Bytes that were still needed for the value being read (bincode's
        /// estimate; the message may need more beyond it).
        needed: usize,
    },
    /// A complete message was followed by extra bytes.
    TrailingBytes {
        /// How many bytes were left over.
        count: usize,
    },
    /// A length prefix, or the body as a whole, exceeds [`MAX_BODY_BYTES`].
    TooLong {
        /// The offending length prefix, when known.
        declared: Option<u64>,
    },
    /// The payload is larger than the receiver accepts for this key (checked before
    /// decoding: a receiver bounds what it spends on one input).
    OverSize {
        /// Length of the payload.
        len: usize,
        /// The receiver's limit.
        limit: usize,
    },
    /// A string is not valid UTF-8.
    InvalidUtf8 {
        /// Bytes of that string that were valid before the first bad one.
        valid_up_to: usize,
    },
    /// Anything else the body decoder refused, e.g. an enum variant index out
    /// of range. The text is the underlying decoder's.
    Malformed {
        /// Explanation from the decoder.
        detail: String,
    },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::MissingHeader { len } => {
                write!(f, "payload of {len} bytes is shorter than the {HEADER_LEN}-byte header")
            }
            DecodeError::WrongVersion { found, expected } => {
                write!(f, "schema version {found}, expected {expected}")
            }
            DecodeError::WrongKind { found, expected } => match Kind::from_byte(*found) {
                Some(k) => write!(f, "payload is a {k}, expected a {expected}"),
                None => write!(f, "kind byte {found} is not a known kind, expected {expected}"),
            },
            DecodeError::Truncated { needed } => {
                write!(f, "truncated: body ended with at least {needed} more bytes needed")
            }
            DecodeError::TrailingBytes { count } => {
                write!(f, "{count} trailing bytes after a complete message")
            }
            DecodeError::TooLong { declared: Some(n) } => {
                write!(f, "length prefix {n} exceeds the {MAX_BODY_BYTES}-byte decode limit")
            }
            DecodeError::TooLong { declared: None } => {
                write!(f, "a string length or the body exceeds the {MAX_BODY_BYTES}-byte decode limit")
            }
            DecodeError::OverSize { len, limit } => write!(f, "payload of {len} bytes exceeds this receiver's limit of {limit} bytes"),
            DecodeError::InvalidUtf8 { valid_up_to } => {
                write!(f, "string is not valid UTF-8 (bad byte after {valid_up_to} valid bytes)")
            }
            DecodeError::Malformed { detail } => write!(f, "malformed body: {detail}"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Encodes `msg` as header + body.
///
/// Never fails: every sequence in these types knows its length and a `Vec`
/// writer cannot fail. A message whose body exceeds [`MAX_BODY_BYTES`] is
/// encoded but will be refused by [`decode`].
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(128);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    out.push(M::KIND as u8);
    bincode::serde::encode_into_std_write(msg, &mut out, encode_config()).expect("bincode cannot fail on these types writing into a Vec");
    out
}

/// Decodes one `M` from exactly `bytes`, strictly: the version and kind must
/// match, the body must be complete, and nothing may follow it. Never panics,
/// and never allocates more than [`MAX_BODY_BYTES`] on behalf of a length prefix.
///
/// Structural validity (shapes, finiteness) is a separate step: see
/// [`Contribution::check`](crate::Contribution::check) and friends.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    // Version before kind: a future version may renumber kinds.
    let Some((header, body)) = bytes.split_first_chunk::<HEADER_LEN>() else {
        return Err(DecodeError::MissingHeader { len: bytes.len() });
    };
    let version = u16::from_le_bytes([header[0], header[1]]);
    if version != SCHEMA_VERSION {
        return Err(DecodeError::WrongVersion { found: version, expected: SCHEMA_VERSION });
    }
    if header[2] != M::KIND as u8 {
        return Err(DecodeError::WrongKind { found: header[2], expected: M::KIND });
    }
    let (msg, used) = bincode::serde::decode_from_slice::<M, _>(body, decode_config()).map_err(from_bincode)?;
    if used != body.len() {
        return Err(DecodeError::TrailingBytes { count: body.len() - used });
    }
    Ok(msg)
}

/// Maps bincode's error onto ours; only the cases these types can produce
/// get their own variant.
fn from_bincode(e: bincode::error::DecodeError) -> DecodeError {
    use bincode::error::DecodeError as B;
    match e {
        B::UnexpectedEnd { additional } => DecodeError::Truncated { needed: additional },
        B::LimitExceeded => DecodeError::TooLong { declared: None },
        B::OutsideUsizeRange(n) => DecodeError::TooLong { declared: Some(n) },
        B::Utf8 { inner } => DecodeError::InvalidUtf8 { valid_up_to: inner.valid_up_to() },
        B::OtherString(s) => match s.strip_prefix(SEQ_TOO_LONG).and_then(|n| n.parse().ok()) {
            Some(n) => DecodeError::TooLong { declared: Some(n) },
            None => DecodeError::Malformed { detail: s },
        },
        other => DecodeError::Malformed { detail: other.to_string() },
    }
}

/// Deserializes a `Vec<T>`, refusing a length prefix above [`MAX_SEQ_LEN`]
/// before reading any element and pre-allocating at most
/// [`MAX_PREALLOC_BYTES`]. Used by every `Vec` field via
/// `#[serde(deserialize_with)]`; for formats without a length hint (JSON) it
/// behaves like the default.
pub(crate) fn bounded_vec<'de, D, T>(deserializer: D) -> Result<Vec<T>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    struct Bounded<T>(PhantomData<T>);

    impl<'de, T: Deserialize<'de>> Visitor<'de> for Bounded<T> {
        type Value = Vec<T>;

        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(f, "a sequence of at most {MAX_SEQ_LEN} elements")
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let hint = seq.size_hint().unwrap_or(0);
            if hint > MAX_SEQ_LEN {
                return Err(serde::de::Error::custom(format_args!("{SEQ_TOO_LONG}{hint}")));
            }
            let cap = hint.min(MAX_PREALLOC_BYTES / std::mem::size_of::<T>().max(1));
            let mut out = Vec::with_capacity(cap);
            while let Some(x) = seq.next_element()? {
                out.push(x);
            }
            Ok(out)
        }
    }

    deserializer.deserialize_seq(Bounded(PhantomData))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Command, Constraint, ConstraintKind, Contribution, Matrix, Model, Pose};

    fn command() -> Command {
        Command { seq: 0x0102, q_v: vec![1.0, -2.0], qdot_v: vec![0.5, 0.0], combiner_id: "main".into() }
    }

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn command_bytes_are_exactly_the_documented_layout() {
        let got = encode(&command());
        let want = concat!(
            "0400",             // version 4, u16 LE
            "02",               // Kind::Command
            "0201000000000000", // seq u64 LE
            "0200000000000000", // q_v length, u64
            "000000000000f03f", // 1.0
            "00000000000000c0", // -2.0
            "0200000000000000", // qdot_v length
            "000000000000e03f", // 0.5
            "0000000000000000", // 0.0
            "0400000000000000", // combiner_id length, u64
            "6d61696e",         // "main", UTF-8
        );
        assert_eq!(hex(&got), want);
        assert_eq!(decode::<Command>(&got), Ok(command()));
    }

    #[test]
    fn legacy_equals_standard_with_fixed_ints() {
        let c = Contribution { task_id: "ä".into(), priority: 3, state_seq: u64::MAX, a: Matrix::zeros(1, 2), lambda: vec![1.5], error_norm: -0.0 };
        let std_fixed = bincode::config::standard().with_fixed_int_encoding();
        assert_eq!(bincode::serde::encode_to_vec(&c, encode_config()).unwrap(), bincode::serde::encode_to_vec(&c, std_fixed).unwrap());
    }

    #[test]
    fn strings_enums_arrays_and_u32_layout() {
        let c = Constraint {
            seq: 1,
            estimator_id: "é".into(),
            kind: ConstraintKind::Revolute,
            direction: [0.0; 3],
            confidence: 0.0,
            axis_point: [0.0; 3],
            axis_direction: [0.0; 3],
            radius: 0.0,
            flags: 0,
        };
        let b = encode(&c);
        assert_eq!(&b[..3], &[4, 0, 4]);
        assert_eq!(&b[3..11], &1u64.to_le_bytes());
        // String: u64 byte count, then UTF-8 bytes.
        assert_eq!(&b[11..21], &[2, 0, 0, 0, 0, 0, 0, 0, 0xc3, 0xa9]);
        // Unit enum: u32 variant index.
        assert_eq!(&b[21..25], &[2, 0, 0, 0]);
        // [f64; 3] ×3 and two f64, with no length prefixes, then the u32 flags.
        assert_eq!(b.len(), 25 + 8 * (3 + 1 + 3 + 3 + 1) + 4);

        let m = Matrix { rows: 7, cols: 0x0100, data: vec![] };
        let body = bincode::serde::encode_to_vec(&m, encode_config()).unwrap();
        assert_eq!(hex(&body), "07000000000100000000000000000000");
    }

    #[test]
    fn header_errors() {
        let good = encode(&command());
        assert_eq!(decode::<Command>(&[]), Err(DecodeError::MissingHeader { len: 0 }));
        assert_eq!(decode::<Command>(&good[..2]), Err(DecodeError::MissingHeader { len: 2 }));

        // Version 1 (before TaskStatus.projected_rank), 2 (before State.sent_ns and
        // Command.combiner_id), 3 (before Constraint.flags) and a future version 5 are refused.
        for version in [1, 2, 3, 5] {
            let mut other = good.clone();
            other[0] = version;
            assert_eq!(decode::<Command>(&other), Err(DecodeError::WrongVersion { found: version.into(), expected: 4 }));
        }

        let err = decode::<Contribution>(&good).unwrap_err();
        assert_eq!(err, DecodeError::WrongKind { found: 2, expected: Kind::Contribution });
        assert_eq!(err.to_string(), "payload is a Command (2), expected a Contribution (3)");

        let mut k9 = good;
        k9[2] = 9;
        assert_eq!(decode::<Command>(&k9).unwrap_err().to_string(), "kind byte 9 is not a known kind, expected Command (2)");
    }

    #[test]
    fn body_errors() {
        let good = encode(&command());
        for len in HEADER_LEN..good.len() {
            assert!(matches!(decode::<Command>(&good[..len]), Err(DecodeError::Truncated { .. })), "cut at {len}");
        }
        let mut long = good.clone();
        long.extend_from_slice(&[0, 0]);
        assert_eq!(decode::<Command>(&long), Err(DecodeError::TrailingBytes { count: 2 }));
    }

    /// Header + seq + a q_v prefix of `n`, nothing else.
    fn command_with_prefix(n: u64) -> Vec<u8> {
        let mut b = encode(&command())[..11].to_vec();
        b.extend_from_slice(&n.to_le_bytes());
        b
    }

    #[test]
    fn over_long_sequence_prefix_is_refused_up_front() {
        for n in [u64::MAX, 1 << 40, (MAX_SEQ_LEN + 1) as u64] {
            assert_eq!(decode::<Command>(&command_with_prefix(n)), Err(DecodeError::TooLong { declared: Some(n) }), "prefix {n}");
        }
        // Within the limit but past the end of the payload: truncated.
        assert!(matches!(decode::<Command>(&command_with_prefix(MAX_SEQ_LEN as u64)), Err(DecodeError::Truncated { .. })));
    }

    #[test]
    fn over_long_string_prefix_is_refused_up_front() {
        // Model starts with the `robot` string.
        let mut b = SCHEMA_VERSION.to_le_bytes().to_vec();
        b.push(Kind::Model as u8);
        b.extend_from_slice(&(1u64 << 40).to_le_bytes());
        b.extend_from_slice(b"lwr");
        let err = decode::<Model>(&b).unwrap_err();
        assert_eq!(err, DecodeError::TooLong { declared: None });
        assert_eq!(err.to_string(), "a string length or the body exceeds the 67108864-byte decode limit");
    }

    #[test]
    fn invalid_utf8_and_bad_enum_index() {
        let model = Model {
            robot: "lwr".into(),
            urdf: String::new(),
            base_link: String::new(),
            tool_link: String::new(),
            joint_names: vec![],
            base_pose: Pose::IDENTITY,
            stiffness: vec![],
            damping: vec![],
            rate_hz: 500.0,
        };
        let mut b = encode(&model);
        b[HEADER_LEN + 8 + 1] = 0xff; // second byte of "lwr"
        assert_eq!(decode::<Model>(&b), Err(DecodeError::InvalidUtf8 { valid_up_to: 1 }));

        let c = Constraint {
            seq: 1,
            estimator_id: String::new(),
            kind: ConstraintKind::Unknown,
            direction: [0.0; 3],
            confidence: 0.0,
            axis_point: [0.0; 3],
            axis_direction: [0.0; 3],
            radius: 0.0,
            flags: 0,
        };
        let mut b = encode(&c);
        let at = HEADER_LEN + 8 + 8; // after seq and the empty string's prefix
        b[at] = 3;
        let err = decode::<Constraint>(&b).unwrap_err();
        assert!(matches!(err, DecodeError::Malformed { .. }), "{err:?}");
        assert_eq!(err.to_string(), "malformed body: invalid value: integer `3`, expected variant index 0 <= i < 3");
    }
}
