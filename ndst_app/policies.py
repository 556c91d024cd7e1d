"""Policy specs -> drivers: `baseline`, `personal:NAME[/ID]`, `scripted:SPEC` (style or persona).

Model folders are laid out by `ndst_app.modelstore.ModelStore`. A personal model names the
BDM it was trained on by hash; loading refuses a PB whose BDM is not the one found beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ndst_app.config import WorldConfig
from ndst_app.data.names import validate_driver_name, validate_session_id
from ndst_app.modelstore import ModelStore
from ndst_app.sim.track import Track


@dataclass(frozen=True)
class PolicySpec:
    """A parsed `--policy` value."""

    kind: str  # "baseline", "personal" or "scripted"
    driver: str = ""  # personal: the driver's name
    model_id: str = ""  # personal: a model id, "" for the newest
    style: str = ""  # scripted: the style spec

    @property
    def label(self) -> str:
        """A folder-safe name for sessions this policy drives."""
        if self.kind == "personal":
            return f"personal-{self.driver}"
        if self.kind == "scripted":
            from ndst_app.drivers.autodrive import autodrive_label

            return "scripted-" + autodrive_label(self.style)
        return "baseline"


def parse_policy(text: str) -> PolicySpec:
    kind, _, rest = text.partition(":")
    if kind == "baseline" and not rest:
        return PolicySpec("baseline")
    if kind == "scripted" and rest:
        from ndst_app.drivers.autodrive import validate_autodrive

        validate_autodrive(rest)  # now, with its own message
        return PolicySpec("scripted", style=rest)
    if kind == "personal" and rest:
        driver, _, model_id = rest.partition("/")
        validate_driver_name(driver)
        if model_id:
            validate_session_id(model_id)
        return PolicySpec("personal", driver=driver, model_id=model_id)
    raise ValueError(
        f"bad policy '{text}' (expected baseline, personal:NAME[/ID] or scripted:SPEC)"
    )


def baseline_dir(models_dir: Path) -> Path:
    return ModelStore(models_dir).baseline


def personal_models(models_dir: Path, driver: str) -> list[Path]:
    """The driver's model folders, oldest first (ids sort by creation time)."""
    return ModelStore(models_dir).personal(driver)


def personal_dir(models_dir: Path, spec: PolicySpec) -> Path:
    return ModelStore(models_dir).find(spec.driver, spec.model_id)


def load_ndst(models_dir: Path, spec: PolicySpec):
    """The NDST policy (frozen BDM, optional PB) and the cards of what was loaded."""
    from ndst_app.nn.checkpoint import file_sha256, load_bdm, load_pb
    from ndst_app.nn.pb import NDST
    from ndst_app.nn.preprocess import ActionScale

    bdm_path = baseline_dir(models_dir)
    bdm, bdm_card = load_bdm(bdm_path)
    cards = {"bdm": bdm_card, "bdm_dir": str(bdm_path)}
    pb = pb_card = None
    if spec.kind == "personal":
        pb_path = personal_dir(models_dir, spec)
        pb, pb_card = load_pb(pb_path, bdm_sha256=file_sha256(bdm_path / "model.pt"))
        cards |= {"pb": pb_card, "pb_dir": str(pb_path)}
    policy = NDST(
        bdm,
        pb,
        ActionScale.from_dict(bdm_card["action_scale"]),
        ActionScale.from_dict(pb_card["action_scale"]) if pb_card else None,
    )
    return policy, cards


def lookahead_of(cards: dict[str, Any]):
    """The look-ahead config of the loaded PB (`sim.lookahead`), None for the paper's PB."""
    from ndst_app.sim.lookahead import LookaheadConfig

    pb_card = cards.get("pb") or {}
    if not pb_card.get("lookahead_size"):
        return None
    if not isinstance(pb_card.get("lookahead"), dict):
        from ndst_app.nn.checkpoint import ModelError

        raise ModelError(f"{cards.get('pb_dir')}: a look-ahead PB whose card has no lookahead")
    return LookaheadConfig.from_dict(pb_card["lookahead"])


def envelope_of(cards: dict[str, Any]):
    """The driver's envelope from the loaded PB's card (`drivers.envelope`), None without."""
    from ndst_app.drivers.envelope import DriverEnvelope

    raw = (cards.get("pb") or {}).get("envelope")
    if raw is None:
        return None
    try:
        return DriverEnvelope.from_dict(raw)
    except (TypeError, ValueError) as e:
        from ndst_app.nn.checkpoint import ModelError

        raise ModelError(f"{cards.get('pb_dir')}/card.json: {e}") from None


def neural_driver(
    models_dir: Path,
    spec: PolicySpec,
    vehicle,
    dt_s: float,
    pb_on: bool = True,
    track: Track | None = None,
):
    """A NeuralDriver for a baseline or personal spec, and a description for metadata.

    One torch thread: two multi-threaded torch processes on two cores made inference 40x
    slower. The track may be set later (`driver.track`), before the drive starts.
    """
    import torch

    from ndst_app.drivers.neural import NeuralDriver

    torch.set_num_threads(1)
    policy, cards = load_ndst(models_dir, spec)
    driver = NeuralDriver(
        policy,
        vehicle,
        dt_s,
        pb_enabled=spec.kind == "personal" and pb_on,
        lookahead=lookahead_of(cards),
        track=track,
        envelope=envelope_of(cards),
    )
    describe = {
        "kind": spec.kind,
        "bdm_dir": cards["bdm_dir"],
        "bdm_sha256": cards["bdm"].get("weights_sha256"),
        "pb_dir": cards.get("pb_dir"),
        "pb_sha256": cards["pb"].get("weights_sha256") if "pb" in cards else None,
        "envelope": (cards.get("pb") or {}).get("envelope"),
    }
    return driver, describe


def make_driver(spec: PolicySpec, models_dir: Path, track: Track, config: WorldConfig, seed=0):
    """A driver for the spec, and a description for the session's metadata."""
    if spec.kind == "scripted":
        from ndst_app.drivers.autodrive import make_autodriver

        driver = make_autodriver(spec.style, track, config.vehicle, config.dt_s, seed)
        return driver, driver.describe()
    return neural_driver(models_dir, spec, config.vehicle, config.dt_s, track=track)
