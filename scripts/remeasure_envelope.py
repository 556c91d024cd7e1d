"""Copy trained PBs with their driver's envelope measured again by this code.

The envelope (drivers/envelope.py) is measured from a PB's training rows and used only while
driving; training never reads it. So when the way it is measured changes, a PB trained
earlier can be driven with the new envelope without training it again: this copies each PB
folder to `--out-models`/personal/<driver>/<id>, re-measures the envelope from the same
sessions (the card's `training_data.sessions`, found in `--sessions-dir`) and records the
old one under `envelope_remeasured`. The source folders are not changed.

Usage: python scripts/remeasure_envelope.py --sessions-dir runs/x/sessions
       --out-models runs/x-models models/personal/<driver>/<id> [...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path


def remeasure(pb_dir: Path, sessions_dir: Path, out_models: Path) -> Path:
    from ndst_app.data.training_set import training_sessions
    from ndst_app.fileio import write_json
    from ndst_app.personalize import measured_envelope
    from ndst_app.version import code_version

    card = json.loads((pb_dir / "card.json").read_text())
    if not card.get("envelope"):
        raise ValueError(f"{pb_dir}: this PB was trained without an envelope")
    wanted = card.get("training_data", {}).get("sessions") or []
    driver = card.get("driver") or pb_dir.parent.name
    sessions, _ = training_sessions(sessions_dir, driver, wanted)
    found = sorted(s.meta.session_id for s in sessions)
    if found != sorted(wanted):
        missing = sorted(set(wanted) - set(found))
        raise ValueError(f"{pb_dir}: training sessions missing from {sessions_dir}: {missing}")
    envelope = measured_envelope(sessions)
    dst = out_models / "personal" / driver / pb_dir.name
    if dst.exists():
        raise ValueError(f"{dst} exists; choose another --out-models")
    tmp = dst.with_name(dst.name + ".copying")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(pb_dir, tmp)
    card["envelope_remeasured"] = {
        "from": str(pb_dir),
        "code_version": code_version(),
        "previous": card["envelope"],
    }
    card["envelope"] = envelope.to_dict()
    write_json(tmp / "card.json", card)
    tmp.rename(dst)
    print(f"{dst}: {envelope.describe()}")
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("pb_dirs", type=Path, nargs="+", help="PB folders (models/personal/D/ID)")
    ap.add_argument("--sessions-dir", type=Path, required=True, help="where their takes are")
    ap.add_argument("--out-models", type=Path, required=True, help="models folder to copy into")
    args = ap.parse_args(argv)
    baseline = args.out_models / "baseline"
    for pb_dir in args.pb_dirs:
        try:
            remeasure(pb_dir, args.sessions_dir, args.out_models)
        except (OSError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    if not baseline.exists():
        # The PBs' parent BDM: the drives load it from the same models folder.
        src = args.pb_dirs[0].resolve().parents[2] / "baseline"
        baseline.symlink_to(src)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
