"""Flags built from config dataclasses (ndst_app/cliflags.py), and the model store's layout."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest

from ndst_app.cli import build_parser
from ndst_app.cli_args import UserError
from ndst_app.cli_drive import NOT_FLAGS
from ndst_app.cliflags import add_config_flags, bounded, field_comments, flag_name, given
from ndst_app.modelstore import ModelStore
from ndst_app.personalize_config import PersonalizeConfig
from ndst_app.workflows.drive import DriveConfig
from ndst_app.workflows.record import RecordConfig
from ndst_app.workflows.route import Route


@dataclass(frozen=True)
class Example:
    name: str  # who it is
    # how far, the comment above
    reach_m: float = 2.5
    loud: bool = False  # says 50 % more


@dataclass(frozen=True)
class Louder(Example):
    loud: bool = True  # a subclass's own comment wins
    mode: Literal["a", "b"] | None = None  # one of two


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


def test_inherited_comments_choices_and_bounds() -> None:
    assert field_comments(Louder) == field_comments(Example) | {
        "loud": "a subclass's own comment wins",
        "mode": "one of two",
    }
    p = argparse.ArgumentParser()
    add_config_flags(p, Louder, only=("mode", "reach_m"), arg_types={"reach_m": bounded(float, 0)})
    assert {a.dest for a in p._actions} == {"help", "mode", "reach_m"}
    assert given(p.parse_args(["--mode", "b", "--reach", "0"]), Louder) == {
        "mode": "b",
        "reach_m": 0.0,
    }
    for bad in (["--mode", "c"], ["--reach", "-1"], ["--reach", "inf"]):
        with pytest.raises(SystemExit):
            p.parse_args(bad)


@pytest.mark.parametrize(("command", "cls"), [("record", RecordConfig), ("drive", DriveConfig)])
def test_every_route_field_is_a_flag_or_deliberately_not(command: str, cls: type) -> None:
    """A field added to Route, RecordConfig or DriveConfig is a flag of its command (with its
    comment as the help), unless cli_drive.NOT_FLAGS names it with a reason."""
    actions = {a.dest: a for a in _subparser(command)._actions}
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    assert fields - actions.keys() <= NOT_FLAGS.keys(), "a config field without a flag"
    assert not NOT_FLAGS.keys() & actions.keys(), "listed as not a flag, but it is one"
    comments = field_comments(cls)
    for name in fields & actions.keys():
        if name not in ("sessions_dir", "models_dir"):  # cli_args.dirs: one help for all
            assert comments[name] and actions[name].help.startswith(comments[name]), name


def test_not_flags_are_fields_with_a_reason() -> None:
    fields = {f.name for cls in (RecordConfig, DriveConfig) for f in dataclasses.fields(cls)}
    assert NOT_FLAGS.keys() <= fields and all(len(why) > 20 for why in NOT_FLAGS.values())


def test_record_and_drive_flags_build_their_configs(tmp_path: Path) -> None:
    argv = ["record", "--driver", "a", "--track", "circuit-test", "--autodrive", "standard"]
    args = build_parser().parse_args([*argv, "--laps", "2", "--dart", "0.05", "--seed", "3"])
    assert args.func.__name__ == "cmd_record"
    assert RecordConfig(**given(args, RecordConfig)) == RecordConfig(
        "a", "standard", track="circuit-test", laps=2, dart_sigma=0.05, seed=3
    )
    argv = ["drive", "--track", "t", "--policy", "personal:x", "--out", str(tmp_path)]
    argv += ["--distance", "50", "--target-profile", "random:4", "--pb", "off"]
    argv += ["--noise", "0.1", "--start-station", "-5", "--start-speed", "3", "--label", "y"]
    args = build_parser().parse_args([*argv, "--models-dir", str(tmp_path / "m")])
    assert DriveConfig(**given(args, DriveConfig)) == DriveConfig(
        "personal:x",
        tmp_path,
        models_dir=tmp_path / "m",
        pb="off",
        noise_sigma=0.1,
        label="y",
        track="t",
        distance_m=50.0,
        target_profile="random:4",
        start_station_m=-5.0,
        start_speed_mps=3.0,
    )
    # The route's own fields are the same flags on both commands.
    route = {f.name for f in dataclasses.fields(Route)}
    flags = [
        {a.dest: a.option_strings for a in _subparser(c)._actions} for c in ("record", "drive")
    ]
    assert all(flags[0][name] == flags[1][name] for name in route)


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
