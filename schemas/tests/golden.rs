//! Golden files: `schemas/golden/<name>.bin` (the encoded sample) and
//! `<name>.json` (serde_json of the same value). They pin the byte layout, and
//! the Python codec's tests read them.
//!
//! Run with `STRATA_BLESS=1` to rewrite them after an intended change.

mod samples;

use std::collections::BTreeSet;
use std::fs;
use std::path::PathBuf;

const BLESS_HINT: &str = "If the change is intended, rewrite the files with\n    \
     STRATA_BLESS=1 cargo test -p strata-schemas --test golden\nand commit schemas/golden/. \
     Changed bytes in an existing .bin mean a wire-format change: bump SCHEMA_VERSION \
     (see schemas/README.md, Versioning).";

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("golden")
}

fn blessing() -> bool {
    std::env::var("STRATA_BLESS").is_ok_and(|v| v == "1")
}

#[test]
fn golden_files_match_samples() {
    let dir = golden_dir();
    let bless = blessing();
    if bless {
        fs::create_dir_all(&dir).unwrap();
    }
    let mut problems = Vec::new();
    let mut expected_files = BTreeSet::new();
    for (name, sample) in samples::all() {
        let files = [(format!("{name}.bin"), sample.encode()), (format!("{name}.json"), sample.to_json().into_bytes())];
        for (file, want) in files {
            let path = dir.join(&file);
            expected_files.insert(file.clone());
            if bless {
                fs::write(&path, &want).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
                continue;
            }
            match fs::read(&path) {
                Ok(got) if got == want => {}
                Ok(got) => problems.push(format!("{file}: differs from the sample ({} bytes on disk, {} expected)", got.len(), want.len())),
                Err(e) => problems.push(format!("{file}: cannot read ({e})")),
            }
        }
    }
    if let Ok(entries) = fs::read_dir(&dir) {
        for entry in entries.flatten() {
            let file = entry.file_name().to_string_lossy().into_owned();
            if !expected_files.contains(&file) {
                problems.push(format!("{file}: no sample has this name; delete it or add the sample"));
            }
        }
    }
    assert!(problems.is_empty(), "golden files in {} are out of date:\n  {}\n{BLESS_HINT}", dir.display(), problems.join("\n  "));
}

/// The committed files decode (binary and JSON) to exactly the samples, so
/// the .json is a faithful description of the .bin.
#[test]
fn golden_files_decode_to_samples() {
    if blessing() {
        return; // being rewritten by the test above, possibly concurrently
    }
    let dir = golden_dir();
    for (name, sample) in samples::all() {
        let bin = fs::read(dir.join(format!("{name}.bin"))).unwrap_or_else(|e| panic!("{name}.bin: {e}\n{BLESS_HINT}"));
        assert_eq!(samples::decode_as(sample.kind(), &bin).as_ref(), Ok(&sample), "{name}.bin");
        let json = fs::read_to_string(dir.join(format!("{name}.json"))).unwrap_or_else(|e| panic!("{name}.json: {e}\n{BLESS_HINT}"));
        assert_eq!(sample.json_like(&json).unwrap(), sample, "{name}.json");
    }
}

/// Every sample round-trips through the codec and fails loudly as the wrong kind.
#[test]
fn samples_round_trip() {
    for (name, sample) in samples::all() {
        let bytes = sample.encode();
        assert_eq!(samples::decode_as(sample.kind(), &bytes).unwrap(), sample, "{name}");
        for other in strata_schemas::Kind::ALL.into_iter().filter(|k| *k != sample.kind()) {
            assert!(matches!(samples::decode_as(other, &bytes), Err(strata_schemas::DecodeError::WrongKind { .. })), "{name} decoded as {other}");
        }
    }
}

/// The annotated hex dump in README.md is the golden `command.bin`, byte for
/// byte, so the spec's example cannot drift from the code.
#[test]
fn readme_hex_dump_is_golden_command() {
    let readme = fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("README.md")).expect("schemas/README.md");
    let marker = "<!-- hexdump: golden/command.bin -->";
    let start = readme.find(marker).expect("README.md lacks the hex dump marker") + marker.len();
    let mut bytes = Vec::new();
    let mut offsets_ok = true;
    // Table rows look like: | 0x03 | `29 00 00 00 00 00 00 00` | seq | ... |
    for line in readme[start..].lines().skip_while(|l| l.trim().is_empty()) {
        let line = line.trim();
        if !line.starts_with('|') {
            break;
        }
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        let Some(offset) = cells.first().and_then(|c| c.strip_prefix("0x")) else {
            continue; // header or separator row
        };
        offsets_ok &= usize::from_str_radix(offset, 16).ok() == Some(bytes.len());
        for b in cells[1].trim_matches('`').split_whitespace() {
            bytes.push(u8::from_str_radix(b, 16).unwrap_or_else(|_| panic!("bad hex byte {b:?}")));
        }
    }
    assert!(offsets_ok, "README hex dump: an offset column disagrees with the byte count");
    let (_, command) = samples::all().into_iter().find(|(n, _)| *n == "command").unwrap();
    assert_eq!(bytes, command.encode(), "README hex dump differs from golden/command.bin");
}
