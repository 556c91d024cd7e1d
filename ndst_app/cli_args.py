"""Argument types and flag groups the `ndst-app` subcommands share."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["UserError", "dirs", "positive"]


class UserError(Exception):
    """A problem with the user's input, reported as one line."""


def positive(kind: type) -> Callable[[str], Any]:
    """An option type: a number of `kind` that must be > 0."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return v

    return parse


def dirs(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sessions-dir", type=Path, default=Path("sessions"), help="recordings (./sessions)"
    )
    p.add_argument("--models-dir", type=Path, default=Path("models"), help="models (./models)")
