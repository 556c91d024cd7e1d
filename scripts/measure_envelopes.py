"""Each driver's envelope as the code on PYTHONPATH measures it, for comparing two versions.

Every driver folder under each SESSIONS_DIR is measured as personalize would
(`personalize.measured_envelope` over the driver's training sessions) and printed as JSON;
`--diff OLD NEW` prints the fields that differ between two such files.

    git worktree add /tmp/old <commit>
    PYTHONPATH=/tmp/old python scripts/measure_envelopes.py runs/x/sessions > old.json
    python scripts/measure_envelopes.py runs/x/sessions > new.json
    python scripts/measure_envelopes.py --diff old.json new.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def measure(dirs: list[Path]) -> dict[str, dict]:
    from ndst_app.data.training_set import training_sessions
    from ndst_app.personalize import measured_envelope

    out = {}
    for d in dirs:
        for driver in sorted(p.name for p in d.iterdir() if p.is_dir()):
            sessions, _ = training_sessions(d, driver)
            if sessions:
                env = measured_envelope(sessions).to_dict()
                env.pop("config", None)
                out[f"{d}/{driver}"] = env
    return out


def diff(old: dict[str, dict], new: dict[str, dict]) -> list[str]:
    lines = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a is None or b is None:
            lines.append(f"{key}: only in {'new' if a is None else 'old'}")
            continue
        lines += [
            f"{key}: {f} {a.get(f)} -> {b.get(f)}"
            for f in sorted(set(a) | set(b))
            if a.get(f) != b.get(f)
        ]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("sessions_dirs", nargs="*", type=Path)
    ap.add_argument("--diff", nargs=2, type=Path, metavar=("OLD", "NEW"))
    args = ap.parse_args()
    if args.diff:
        old, new = (json.loads(p.read_text()) for p in args.diff)
        lines = diff(old, new)
        print("\n".join(lines))
        print(f"{len(old)} drivers, {len(lines)} fields differ")
        return
    print(json.dumps(measure(args.sessions_dirs), indent=1))


if __name__ == "__main__":
    main()
