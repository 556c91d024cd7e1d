"""Model folders: `model.pt` (a plain state_dict) beside `card.json` (what it is, how it was made).

Weights are loaded with `torch.load(weights_only=True)`, which refuses anything but tensors
and plain containers, so opening a model someone sent you cannot execute code. Everything
needed to rebuild the network (architecture, input crop, action scale) is in the card, so the
weights file never has to carry code.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ndst_app import __version__
from ndst_app.fileio import atomic_write, write_json
from ndst_app.jsonvalues import short_repr
from ndst_app.nn.bdm import BDM
from ndst_app.nn.pb import PB
from ndst_app.nn.preprocess import ActionScale, InputConfig

WEIGHTS_NAME = "model.pt"
CARD_NAME = "card.json"
CARD_FORMAT_VERSION = 1

# Fields every card must have, per architecture; save_model fills the ones it can derive.
_COMMON_FIELDS = (
    "format_version",
    "architecture",
    "action_scale",
    "training_data",
    "metrics",
    "code_version",
    "weights_sha256",
)
REQUIRED_CARD_FIELDS: dict[str, tuple[str, ...]] = {
    "BDM": (*_COMMON_FIELDS, "input_config", "road_features_size"),
    "PB": (*_COMMON_FIELDS, "road_features_size", "parent_bdm_sha256"),
}


# Far above any network here (the BDM's road features: 7,040 values; the look-ahead: 8 bins).
MAX_FEATURES = 1_000_000


class ModelError(ValueError):
    """A model folder that cannot be used; the message names the offending file."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes (how a PB card names the BDM it was trained on)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _torch_bytes(obj: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _architecture(model: nn.Module) -> str:
    if isinstance(model, BDM):
        return "BDM"
    if isinstance(model, PB):
        return "PB"
    raise TypeError(f"save_model: expected a BDM or a PB, got {type(model).__name__}")


def save_model(directory: str | os.PathLike[str], model: nn.Module, card: dict[str, Any]) -> Path:
    """Write `model.pt` and `card.json` into `directory` (created if needed).

    `card` must give `action_scale` (an ActionScale or its dict) and, for a PB,
    `parent_bdm_sha256`; `training_data` and `metrics` default to empty. The architecture,
    input config, road-feature size, code version and weights hash are filled in here.
    Returns the path of `model.pt`.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arch = _architecture(model)
    full: dict[str, Any] = {"training_data": {}, "metrics": {}, "code_version": __version__}
    full.update(card)
    scale = full.get("action_scale")
    if isinstance(scale, ActionScale):
        full["action_scale"] = scale.to_dict()
    elif isinstance(scale, dict):
        full["action_scale"] = ActionScale.from_dict(scale).to_dict()
    else:
        raise ModelError(f"save_model: card for {directory} needs an action_scale")
    full["format_version"] = CARD_FORMAT_VERSION
    full["architecture"] = arch
    full["road_features_size"] = model.road_features_size
    if isinstance(model, PB):
        full["lookahead_size"] = model.lookahead_size
    if isinstance(model, BDM):
        full["input_config"] = model.input_cfg.to_dict()
    else:
        parent = full.get("parent_bdm_sha256")
        if not (isinstance(parent, str) and len(parent) == 64):
            raise ModelError(
                f"save_model: a PB card needs parent_bdm_sha256 (64 hex digits), got {parent!r}"
            )
    full["created_utc"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")

    weights = directory / WEIGHTS_NAME
    # Fresh contiguous copies: the file then holds just these tensors in the default layout,
    # whatever views or memory formats the live model uses.
    state = {
        k: v.detach().to("cpu", memory_format=torch.contiguous_format, copy=True)
        for k, v in model.state_dict().items()
    }
    # Serialised in memory, written by Python: a full disk is then an OSError, where torch's
    # own file writer raises a RuntimeError about its zip container.
    atomic_write(weights, lambda p: p.write_bytes(_torch_bytes(state)))
    full["weights_sha256"] = file_sha256(weights)
    write_json(directory / CARD_NAME, full, sort_keys=True)
    return weights


def read_card(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed and checked `card.json` of a model folder (weights are not read)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ModelError(f"model folder {directory} does not exist")
    card_path = directory / CARD_NAME
    if not card_path.is_file():
        raise ModelError(f"{card_path} is missing")
    try:
        card = json.loads(card_path.read_text(encoding="utf-8"))
    except RecursionError:
        raise ModelError(f"{card_path}: nested too deeply to be a model card") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        # ValueError: JSONDecodeError, and integers beyond Python's digit limit.
        raise ModelError(f"{card_path} is not valid JSON: {exc}") from None
    if not isinstance(card, dict):
        raise ModelError(f"{card_path} must hold a JSON object")
    arch = card.get("architecture")
    if not isinstance(arch, str) or arch not in REQUIRED_CARD_FIELDS:
        raise ModelError(f"{card_path}: unknown architecture {arch!r} (expected BDM or PB)")
    missing = [f for f in REQUIRED_CARD_FIELDS[arch] if f not in card]
    if missing:
        raise ModelError(f"{card_path} is missing field(s): {', '.join(missing)}")
    if card["format_version"] != CARD_FORMAT_VERSION:
        raise ModelError(
            f"{card_path}: format_version {card['format_version']!r} is not supported "
            f"(this code reads {CARD_FORMAT_VERSION})"
        )
    try:
        ActionScale.from_dict(card["action_scale"])
        if arch == "BDM":
            InputConfig.from_dict(card["input_config"])
    except ValueError as exc:
        raise ModelError(f"{card_path}: {exc}") from exc
    for key, limit in (("road_features_size", MAX_FEATURES), ("lookahead_size", MAX_FEATURES)):
        if key not in card and key == "lookahead_size":
            continue
        size = card[key]
        lowest = 1 if key == "road_features_size" else 0
        if isinstance(size, bool) or not isinstance(size, int) or not lowest <= size <= limit:
            # A size of 10^12 would have torch allocate petabytes before any check.
            raise ModelError(
                f"{card_path}: {key} must be an integer in {lowest}..{limit}, "
                f"got {short_repr(size)}"
            )
    for key in ("weights_sha256", "parent_bdm_sha256"):
        if key in card and not _is_sha256(card[key]):
            raise ModelError(
                f"{card_path}: {key} must be 64 hex digits, got {short_repr(card[key])}"
            )
    return card


def _is_sha256(v: object) -> bool:
    return isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)


def _load_weights(directory: Path, card: dict[str, Any], model: nn.Module) -> None:
    weights = directory / WEIGHTS_NAME
    if not weights.is_file():
        raise ModelError(f"{weights} is missing")
    if file_sha256(weights) != card["weights_sha256"]:
        raise ModelError(
            f"{weights} does not match the weights_sha256 in {directory / CARD_NAME} "
            "(truncated, corrupted, or replaced without its card)"
        )
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for bad zips and pickles
        raise ModelError(f"{weights} cannot be read (corrupt or truncated?): {exc}") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelError(f"{weights} does not hold a state_dict of tensors")
    expected = model.state_dict()
    problems = [f"missing {k}" for k in expected if k not in state]
    problems += [f"unexpected {k}" for k in state if k not in expected]
    problems += [
        f"{k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    if problems:
        shown = "; ".join(problems[:5]) + ("; ..." if len(problems) > 5 else "")
        raise ModelError(f"{weights} is not a {card['architecture']} as its card says: {shown}")
    model.load_state_dict(state, strict=True)
    model.eval()


def load_bdm(directory: str | os.PathLike[str]) -> tuple[BDM, dict[str, Any]]:
    """A BDM in eval mode and its card; ModelError naming the file if anything is wrong."""
    directory = Path(directory)
    card = read_card(directory)
    if card["architecture"] != "BDM":
        raise ModelError(f"{directory / CARD_NAME} describes a {card['architecture']}, not a BDM")
    model = BDM(InputConfig.from_dict(card["input_config"]))
    if model.road_features_size != card["road_features_size"]:
        raise ModelError(
            f"{directory / CARD_NAME}: road_features_size {card['road_features_size']} does not "
            f"match its input_config ({model.road_features_size})"
        )
    _load_weights(directory, card, model)
    return model, card


def load_pb(
    directory: str | os.PathLike[str], bdm_sha256: str | None = None
) -> tuple[PB, dict[str, Any]]:
    """A PB in eval mode and its card. With `bdm_sha256` (file_sha256 of the BDM's model.pt),
    a PB trained on a different BDM is refused: its road features would mean other things."""
    directory = Path(directory)
    card = read_card(directory)
    if card["architecture"] != "PB":
        raise ModelError(f"{directory / CARD_NAME} describes a {card['architecture']}, not a PB")
    if bdm_sha256 is not None and card["parent_bdm_sha256"] != bdm_sha256:
        raise ModelError(
            f"{directory / CARD_NAME}: this PB was trained on BDM {card['parent_bdm_sha256'][:12]}"
            f", not on the loaded BDM {bdm_sha256[:12]}"
        )
    # Cards written before the look-ahead option have no lookahead_size: the paper's PB.
    model = PB(card["road_features_size"], lookahead_size=int(card.get("lookahead_size", 0)))
    _load_weights(directory, card, model)
    return model, card
