//! The pure-Python codec and the Rust codec agree: Python encodes every
//! sample (from the golden .json files) and Rust decodes the bytes back to
//! exactly the Rust samples.
//!
//! Needs `python3` (3.9+) on PATH; fails, rather than skips, without it.

mod samples;

use std::collections::BTreeSet;
use std::fs;
use std::path::PathBuf;
use std::process::Command;

#[test]
fn python_encoded_samples_decode_to_rust_samples() {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let script = manifest.join("python").join("strata_schemas.py");
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("strata-schemas-python-interop-{}", std::process::id()));
    let _ = fs::remove_dir_all(&out);

    let run = Command::new("python3")
        .arg(&script)
        .arg("encode-samples")
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("could not run `python3 {}`: {e}\nThis test needs Python 3.9+ on PATH as `python3`.", script.display()));
    assert!(
        run.status.success(),
        "`python3 {} encode-samples {}` failed ({}):\n{}",
        script.display(),
        out.display(),
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );

    let written: BTreeSet<String> = fs::read_dir(&out)
        .expect("python wrote no output directory")
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let all = samples::all();
    let expected: BTreeSet<String> = all.iter().map(|(n, _)| format!("{n}.bin")).collect();
    assert_eq!(
        written, expected,
        "python encoded a different set of samples than the Rust samples; \
         are schemas/golden/*.json up to date (see the golden test)?"
    );

    for (name, sample) in &all {
        let bytes = fs::read(out.join(format!("{name}.bin"))).unwrap();
        let decoded = samples::decode_as(sample.kind(), &bytes).unwrap_or_else(|e| panic!("{name}: Rust cannot decode the Python bytes: {e}"));
        assert_eq!(&decoded, sample, "{name}: Python bytes decode to a different message");
        assert_eq!(bytes, sample.encode(), "{name}: Python and Rust bytes differ");
    }
    let _ = fs::remove_dir_all(&out);
}
