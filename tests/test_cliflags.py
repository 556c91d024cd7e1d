"""Flags built from config dataclasses (ndst_app/cliflags.py), and the model store's layout."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import pytest

from ndst_app.cli import build_parser
from ndst_app.cli_args import UserError
from ndst_app.cliflags import add_config_flags, field_comments, flag_name, given
from ndst_app.modelstore import ModelStore
from ndst_app.personalize_config import PersonalizeConfig


@dataclass(frozen=True)
class Example:
    name: str  # who it is
    # how far, the comment above
    reach_m: float = 2.5
    loud: bool = False  # says 50 % more


def _subparser(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sub.choices[name]


def test_comments_names_and_given() -> None:
    assert field_comments(Example) == {
        "name": "who it is",
        "reach_m": "how far, the comment above",
        "loud": "says 50 % more",
    }
    assert flag_name("pedal_window_s") == "--pedal-window" and flag_name("seed") == "--seed"
    p = argparse.ArgumentParser()
    add_config_flags(p, Example)
    assert "says 50 % more" in p.format_help()
    args = p.parse_args(["--name", "a", "--reach", "3", "--loud"])
    assert given(args, Example) == {"name": "a", "reach_m": 3.0, "loud": True}
    assert given(p.parse_args(["--name", "b"]), Example) == {"name": "b"}
    with pytest.raises(SystemExit):
        p.parse_args(["--reach", "1"])  # --name is required: the field has no default
    with pytest.raises(SystemExit):
        p.parse_args(["--name", "a", "--reach", "nan"])


@pytest.mark.parametrize("command", ["personalize", "reproduce"])
def test_every_personalize_option_is_a_flag(command: str) -> None:
    dests = {a.dest for a in _subparser(command)._actions}
    assert {f.name for f in dataclasses.fields(PersonalizeConfig)} <= dests


def test_personalize_flags_lay_over_the_base() -> None:
    from ndst_app.cli_train import personalize_config

    args = build_parser().parse_args(
        ["personalize", "--driver", "a", "--no-lookahead", "--pedal-window", "0.5"]
    )
    cfg = personalize_config(args, PersonalizeConfig.paper())
    assert cfg == PersonalizeConfig.paper(lookahead=False, pedal_window_s=0.5)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["personalize", "--driver", "a", "--epochs", "0"])
    args = build_parser().parse_args(["personalize", "--driver", "a", "--val-fraction", "1.5"])
    with pytest.raises(UserError, match="val_fraction"):
        personalize_config(args, PersonalizeConfig())


def _model(folder: Path, complete: bool = True) -> Path:
    folder.mkdir(parents=True)
    (folder / "model.pt").write_bytes(b"w")
    if complete:
        (folder / "card.json").write_text("{}")
    return folder


def test_model_store_layout(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    assert store.baseline == tmp_path / "baseline" and store.newest("alice") is None
    with pytest.raises(ValueError, match="no personal model"):
        store.find("alice")
    old = _model(tmp_path / "personal" / "alice" / "20260101-000000-aaaa")
    new = _model(tmp_path / "personal" / "alice" / "20260102-000000-aaaa")
    _model(tmp_path / "personal" / "alice" / "20260103-000000-aaaa", complete=False)
    assert store.personal("alice") == [old, new] and store.newest("alice") == new
    assert store.find("alice", old.name) == old
    with pytest.raises(FileExistsError):
        store.unclaimed("alice", new.name)
    claimed = store.claim("alice")
    assert claimed.parent == store.driver_dir("alice") and not any(claimed.iterdir())
    work = _model(claimed / ".training")
    ModelStore.publish(work, claimed)
    assert store.newest("alice") == claimed and not work.exists()
