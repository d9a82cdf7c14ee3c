"""Compare the metrics.json of two sets of lockstep runs, key by key.

    python3 tests/tools/compare_metrics.py BEFORE_DIR AFTER_DIR

Each DIR holds one run directory per set (`strata run deploy/<set>.toml --lockstep
--out DIR/<set>`). A refactoring must leave every figure identical. Ignored, because they
differ between two runs of the same build: wall_s and file; combiner_cycles (the last
Status the launcher saw); recording (Status goes out at a rate of wall time); simulated_s
(how far a lockstep set runs past its end before it is stopped).
Exit status 1 when any set differs or is missing.
"""
import json
import os
import sys

IGNORED = {"wall_s", "file", "combiner_cycles", "recording", "simulated_s"}


def figures(path):
    with open(path) as f:
        return {k: v for k, v in json.load(f).items() if k not in IGNORED}


def differences(a, b, at=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                yield f"{at}/{k} only in {'before' if k in a else 'after'}"
            else:
                yield from differences(a[k], b[k], f"{at}/{k}")
    elif a != b:
        yield f"{at}: {a!r} != {b!r}"


def main(before, after):
    bad = 0
    for name in sorted(os.listdir(before)):
        pa, pb = os.path.join(before, name, "metrics.json"), os.path.join(after, name, "metrics.json")
        if not os.path.exists(pa):
            continue
        if not os.path.exists(pb):
            print(f"{name}: missing in {after}")
            bad += 1
            continue
        diff = list(differences(figures(pa), figures(pb)))
        print(f"{name}: {'identical' if not diff else 'DIFFERS'}")
        for line in diff:
            print("   ", line)
        bad += bool(diff)
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2]))
