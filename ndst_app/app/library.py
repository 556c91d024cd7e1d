"""What is on disk for the GUI: a driver's sessions, coverage and models; loading policies.

Runs on the app's background I/O thread (reading sessions and model files must not stall the
driving loop); results go back to the loop as `Loaded` commands.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ndst_app.analysis.coverage import Coverage, coverage_of_sessions
from ndst_app.analysis.metrics import load_session_tracks
from ndst_app.analysis.training_rows import IntentConfig, session_excursions
from ndst_app.config import VehicleConfig
from ndst_app.data.session import Session, scan_sessions
from ndst_app.data.training_set import left_out
from ndst_app.policies import PolicySpec, baseline_dir, parse_policy, personal_models


@dataclass
class DriverData:
    """One driver's sessions and models, as listed in the panels."""

    driver: str
    rows: list[dict[str, Any]] = field(default_factory=list)  # newest first
    coverage: Coverage | None = None  # of the sessions Personalize would use
    models: list[str] = field(default_factory=list)  # "personal:<driver>/<id>", newest first
    own_sessions: list[Session] = field(default_factory=list)  # complete own drives, newest first
    broken: list[str] = field(default_factory=list)  # sessions that do not open, and why


def trainable(s: Session) -> bool:
    """Whether Personalize learns from the session (`personalize.training_sessions`' rule)."""
    return left_out(s) is None


def training_use(s: Session) -> str:
    """What Personalize takes of a session, for the session list."""
    why = left_out(s)
    if why is not None:
        return why
    m = s.meta
    if m.excluded:
        gone = sum(max(0.0, min(b, m.duration_s) - max(a, 0.0)) for a, b in m.excluded)
        return f"{gone:.0f} s excluded"
    return "used"


def load_driver_data(
    sessions_dir: Path, models_dir: Path, driver: str, excursions: IntentConfig | None = None
) -> DriverData:
    """`excursions`: the margins Personalize leaves out around an excursion off the road
    (`PersonalizeConfig.excursion_margins`), so that coverage counts what it trains on; None
    counts every row."""
    sessions, broken = scan_sessions(sessions_dir, driver)
    newest = sorted(sessions, key=lambda s: s.meta.session_id, reverse=True)
    rows = [
        {
            "id": s.meta.session_id,
            "track": Path(s.meta.track).stem,
            "source": "autopilot" if s.meta.source == "policy" else s.meta.source,
            "duration_s": s.meta.duration_s,
            "frames": s.meta.frame_count,
            "complete": s.meta.complete,
            "training": training_use(s),
            "path": s.path,
        }
        for s in newest
    ]
    own = [s for s in newest if trainable(s)]
    left = None
    if excursions is not None:
        tracks = load_session_tracks(own)
        left = [session_excursions(s, excursions, tracks[s.meta.track]) for s in own]
    coverage = coverage_of_sessions(own, left_out=left) if own else None
    models = [f"personal:{driver}/{p.name}" for p in reversed(personal_models(models_dir, driver))]
    return DriverData(
        driver, rows, coverage, models, own, [f"{b.path.name}: {b.error}" for b in broken]
    )


def baseline_status(models_dir: Path) -> tuple[bool, str]:
    """Whether the shipped baseline is there (without loading torch)."""
    d = baseline_dir(models_dir)
    if (d / "model.pt").is_file() and (d / "card.json").is_file():
        return True, str(d)
    return False, (
        f"No baseline model in {d}: the autopilot, A/B and Personalize need one "
        "(`ndst-app train-baseline --out models/baseline`). Driving and recording work."
    )


@dataclass
class LoadedPolicy:
    """A neural driver ready to drive, and what it is."""

    key: str  # the model key it was loaded from
    label: str  # for the HUD: "baseline", "alice/20250101-..."
    driver: Any  # ndst_app.drivers.neural.NeuralDriver
    describe: dict[str, Any]  # for a recorded session's meta


def policy_label(spec: PolicySpec) -> str:
    if spec.kind == "personal":
        return f"{spec.driver}/{spec.model_id}" if spec.model_id else spec.driver
    return spec.kind


def load_policy(
    models_dir: Path, key: str, vehicle: VehicleConfig, dt_s: float, pb_on: bool = True
) -> LoadedPolicy:
    """A NeuralDriver for 'baseline' or 'personal:<driver>/<id>' (torch, one thread)."""
    from ndst_app.policies import neural_driver

    spec = parse_policy(key)
    if spec.kind == "scripted":
        raise ValueError("the app's autopilot drives neural policies only")
    # The track is set by the loop before each drive (a look-ahead PB and the envelope read it).
    driver, describe = neural_driver(models_dir, spec, vehicle, dt_s, pb_on)
    return LoadedPolicy(key, policy_label(spec), driver, describe)


def warm_up(models_dir: Path) -> None:
    """Import torch and read the baseline once, so the first Autopilot click is quick."""
    ok, _ = baseline_status(models_dir)
    if ok:
        load_policy(models_dir, "baseline", VehicleConfig(), 0.05)
