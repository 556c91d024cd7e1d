"""Run the fuzz suite and print its case classes with counts, the table in docs/results.md.

    python scripts/fuzz_counts.py            # the default tier: 30 examples per test
    python scripts/fuzz_counts.py --long     # the slow tier too: 600 more per test

Each generated example ends in a correct result or a clean error (one line naming the file,
exit code 2 on the command line); anything else fails the suite, and this script with it.
The counts include the examples Hypothesis replays while shrinking, so they vary a little
from run to run; the case classes do not.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--long", action="store_true", help="also the slow tier's long runs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as d:
        counts_file = Path(d) / "counts.json"
        marks = "slow or not slow" if args.long else "not slow"
        env = os.environ | {"NDST_FUZZ_COUNTS": str(counts_file), "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
            + ["tests/test_fuzz.py", "-m", marks],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0 or not counts_file.is_file():
            print(proc.stdout[-3000:], proc.stderr[-2000:], sep="\n", file=sys.stderr)
            print("fuzz_counts: the fuzz suite failed", file=sys.stderr)
            return 1
        counts = json.loads(counts_file.read_text())
    total = {"tried": 0, "clean error": 0, "correct result": 0}
    print("| case class | tried | clean error | correct result |")
    print("| --- | ---: | ---: | ---: |")
    for case, c in sorted(counts.items()):
        row = [c.get(k, 0) for k in total]
        for k, v in zip(total, row, strict=True):
            total[k] += v
        print(f"| {case} | " + " | ".join(str(v) for v in row) + " |")
    print("| all | " + " | ".join(str(v) for v in total.values()) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
