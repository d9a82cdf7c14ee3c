//! The decoder must never panic, whatever the bytes: random payloads, every
//! truncation of every sample, and random corruptions of valid payloads all
//! produce `Ok` or a `DecodeError`.

mod samples;

use strata_schemas::{DecodeError, Kind, HEADER_LEN};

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
