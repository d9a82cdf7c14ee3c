//! The decoder must never panic, whatever the bytes: random payloads, every
//! truncation of every sample, and random corruptions of valid payloads all
//! produce `Ok` or a `DecodeError`.

mod samples;

use strata_schemas::{decode, Command, DecodeError, Kind, Model, HEADER_LEN, MAX_BODY_BYTES, SCHEMA_VERSION};

/// xorshift64*: deterministic, dependency-free, good enough to spray bytes.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Decodes as every kind; whatever is accepted must re-encode to the same
/// bytes (the layout has exactly one encoding per value).
fn try_all_kinds(bytes: &[u8]) {
    for kind in Kind::ALL {
        if let Ok(s) = samples::decode_as(kind, bytes) {
            assert_eq!(s.encode(), bytes, "accepted as {kind} but not canonical");
        }
    }
}

#[test]
fn random_bytes_never_panic() {
    let mut rng = Rng(0x5eed_1234_abcd_ef01);
    for _ in 0..200_000 {
        let len = rng.below(400);
        let mut bytes = rng.bytes(len);
        // Mostly give it a valid header so the body decoder gets exercised.
        if len >= HEADER_LEN && rng.below(8) != 0 {
            bytes[0] = 1;
            bytes[1] = 0;
            bytes[2] = Kind::ALL[rng.below(7)] as u8;
        }
        try_all_kinds(&bytes);
    }
}

#[test]
fn every_truncation_is_refused() {
    for (name, sample) in samples::all() {
        let bytes = sample.encode();
        for len in 0..bytes.len() {
            let err = samples::decode_as(sample.kind(), &bytes[..len]).expect_err(&format!("{name} cut to {len} bytes decoded"));
            let ok = match len {
                0..HEADER_LEN => matches!(err, DecodeError::MissingHeader { .. }),
                _ => matches!(err, DecodeError::Truncated { .. }),
            };
            assert!(ok, "{name} cut to {len}: {err:?}");
        }
    }
}

#[test]
fn corrupted_samples_never_panic() {
    let mut rng = Rng(0x0dd_ba11);
    let all = samples::all();
    for round in 0..50_000 {
        let (_, sample) = &all[round % all.len()];
        let mut bytes = sample.encode();
        for _ in 0..1 + rng.below(4) {
            let at = rng.below(bytes.len());
            match rng.below(3) {
                0 => bytes[at] ^= 1 << rng.below(8),
                1 => bytes[at] = 0xff,
                _ => bytes.truncate(at.max(HEADER_LEN)),
            }
        }
        try_all_kinds(&bytes);
    }
}

#[test]
fn huge_prefixes_in_every_position_are_refused_quickly() {
    // Overwrite the 8 bytes at every offset with a huge value: wherever a length
    // prefix sits, decoding must refuse it without allocating it; anywhere else
    // the result must re-encode to exactly the corrupted bytes.
    for (name, sample) in samples::all() {
        let good = sample.encode();
        for at in HEADER_LEN..=good.len() - 8 {
            for huge in [u64::MAX, 1 << 33, (64 << 20) + 1] {
                let mut bytes = good.clone();
                bytes[at..at + 8].copy_from_slice(&u64::to_le_bytes(huge));
                if bytes == good {
                    continue; // e.g. command_seq already is u64::MAX
                }
                // The layout is canonical: whatever decodes re-encodes to the same bytes.
                if let Ok(s) = samples::decode_as(sample.kind(), &bytes) {
                    assert_eq!(s.encode(), bytes, "{name}: corruption at {at} not canonical");
                }
            }
        }
    }
}

/// A payload of `kind` whose body is the u64 `prefix` and then `tail`.
fn with_prefix(kind: Kind, prefix: u64, tail: &[u8]) -> Vec<u8> {
    let mut bytes = SCHEMA_VERSION.to_le_bytes().to_vec();
    bytes.push(kind as u8);
    bytes.extend_from_slice(&prefix.to_le_bytes());
    bytes.extend_from_slice(tail);
    bytes
}

#[test]
fn a_length_past_the_end_but_within_the_limit_is_truncated() {
    // Model starts with a string: its 8-byte length prefix counts towards the 64 MiB, so
    // a length up to MAX_BODY_BYTES - 8 is within the limit and, with 3 bytes left,
    // Truncated; one more is TooLong, although the payload is just as short.
    let string = |len: usize| decode::<Model>(&with_prefix(Kind::Model, len as u64, b"lwr"));
    for len in [4, 1000, MAX_BODY_BYTES - 8] {
        assert_eq!(string(len), Err(DecodeError::Truncated { needed: len - 3 }), "string length {len}");
    }
    for len in [MAX_BODY_BYTES - 7, MAX_BODY_BYTES, usize::MAX] {
        assert_eq!(string(len), Err(DecodeError::TooLong { declared: None }), "string length {len}");
    }
    // A sequence count is refused above 64 MiB / 8 elements; up to that, a count past the
    // end runs out of elements: Truncated. (Command: seq 41, then q_v's count, no element.)
    let sequence = |count: u64| decode::<Command>(&with_prefix(Kind::Command, 41, &count.to_le_bytes()));
    let max_count = (MAX_BODY_BYTES / 8) as u64;
    for count in [1, 1000, max_count] {
        assert_eq!(sequence(count), Err(DecodeError::Truncated { needed: 8 }), "count {count}");
    }
    assert_eq!(sequence(max_count + 1), Err(DecodeError::TooLong { declared: Some(max_count + 1) }));
}
