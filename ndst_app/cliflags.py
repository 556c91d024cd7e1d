"""Command-line flags built from a config dataclass: one field, one flag, its comment the help.

A field `pedal_window_s: float = 1.0  # the pedal averaged over this window` becomes
`--pedal-window S` (a unit suffix such as `_s`, `_m`, `_mps` or `_epochs` is left out of the
flag), typed by its annotation, with the comment beside or above the field as its help and
the field's default shown. Flags default to None, so `given(args, cls)` holds only what the
user typed and a caller lays it over whatever base config applies
(`dataclasses.replace(PersonalizeConfig.paper(), **given(args, PersonalizeConfig))`).
Booleans are `--x/--no-x`, a `Literal[...]` field is a choice, a float must be finite (and
`bounded` adds limits). Fields a config inherits keep the comments of the class that declares
them. A new config field is then a new flag with no other code.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import io
import math
import textwrap
import tokenize
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["add_config_flags", "bounded", "field_comments", "finite_float", "flag_name", "given"]

UNIT_SUFFIXES = ("_s", "_m", "_mps", "_mps2", "_hz", "_epochs", "_rad")


def finite_float(text: str) -> float:
    """A float option that must be a real number: `nan` or `inf` would run a drive of NaNs."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return v


def bounded(
    kind: type, low: float | None = None, high: float | None = None, unit: str = ""
) -> Callable[[str], Any]:
    """An option type: a finite number of `kind` within [low, high] (None: no bound there)."""

    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if low is not None and v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low:g}{unit}, got {text}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"must be at most {high:g}{unit}, got {text}")
        return v

    return parse


def flag_name(field_name: str) -> str:
    """`pedal_window_s` -> `--pedal-window`."""
    for suffix in UNIT_SUFFIXES:
        if field_name.endswith(suffix) and len(field_name) > len(suffix):
            field_name = field_name[: -len(suffix)]
            break
    return "--" + field_name.replace("_", "-")


def field_comments(cls: type) -> dict[str, str]:
    """Each field's comment: the one on its line, else the comment lines right above it; an
    inherited field's from the base class that declares it (a subclass may override it)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            out |= _own_comments(klass)
    return out


@functools.cache
def _own_comments(cls: type) -> dict[str, str]:
    """The comments of the fields declared in `cls`'s own body."""
    source = textwrap.dedent(inspect.getsource(cls))
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    lines = source.splitlines()
    out: dict[str, str] = {}
    body = ast.parse(source).body[0]
    assert isinstance(body, ast.ClassDef)
    for node in body.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        line = node.lineno
        if line in comments and not lines[line - 1].lstrip().startswith("#"):
            out[node.target.id] = comments[line]
            continue
        above = []
        i = line - 1
        while i in comments and lines[i - 1].lstrip().startswith("#"):
            above.insert(0, comments[i])
            i -= 1
        out[node.target.id] = " ".join(above)
    return out


def _base_type(annotation: Any) -> Any:
    """`int | None` -> int, `Literal["a", "b"] | None` -> Literal["a", "b"]; else unchanged."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _default_text(f: dataclasses.Field) -> str | None:
    if f.default is dataclasses.MISSING or f.default is None:
        return None
    if isinstance(f.default, float):
        return f"{f.default:g}"
    return str(f.default)


def add_config_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    skip: Iterable[str] = (),
    only: Iterable[str] | None = None,
    flags: Mapping[str, str] | None = None,
    arg_types: Mapping[str, Callable[[str], Any]] | None = None,
    metavars: Mapping[str, str] | None = None,
    helps: Mapping[str, str] | None = None,
    notes: Mapping[str, str] | None = None,
    shown_defaults: Mapping[str, Any] | None = None,
) -> None:
    """One flag per field of dataclass `cls` (except `skip`; only `only`, in `cls`'s order,
    when given), dest = the field name.

    `flags` renames a field's flag, `arg_types` parses it otherwise than by its annotation,
    `helps` replaces its comment, `notes` adds to it (a limit its type enforces),
    `shown_defaults` is the default the help names where the caller's base config differs
    from the field's default. A field without a default is a required flag (a caller puts
    fields that need one of several into a required mutually exclusive group instead).
    """
    flags, arg_types, metavars = flags or {}, arg_types or {}, metavars or {}
    helps, notes, shown_defaults = helps or {}, notes or {}, shown_defaults or {}
    skip, chosen = set(skip), None if only is None else set(only)
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init or (chosen is not None and f.name not in chosen):
            continue
        kind = _base_type(hints[f.name])
        text = helps.get(f.name) or comments.get(f.name) or f.name.replace("_", " ")
        if f.name in notes:
            text = f"{text}; {notes[f.name]}"
        shown = str(shown_defaults[f.name]) if f.name in shown_defaults else _default_text(f)
        if shown is not None:
            text = f"{text} ({shown})" if kind is not bool else f"{text} (default: {shown})"
        flag = flags.get(f.name, flag_name(f.name))
        # argparse formats help with %: a "20 %" in a comment must stay a percent sign.
        kwargs: dict[str, Any] = {"dest": f.name, "default": None, "help": text.replace("%", "%%")}
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            kwargs["required"] = True
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is typing.Literal and f.name not in arg_types:
            # argparse names the choices in the usage and in its error line.
            kwargs["choices"] = typing.get_args(kind)
        else:
            parse = arg_types.get(f.name) or {float: finite_float, int: int, Path: Path}.get(
                kind, str
            )
            kwargs["type"] = parse
            kwargs["metavar"] = metavars.get(f.name, flag.lstrip("-").upper().replace("-", "_"))
        parser.add_argument(flag, **kwargs)


def given(args: argparse.Namespace, cls: type, skip: Iterable[str] = ()) -> dict[str, Any]:
    """The fields of `cls` the user set on the command line (flags left out are None)."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(cls)
        if f.name not in skip and getattr(args, f.name, None) is not None
    }
