"""Argument types and flag groups the `ndst-app` subcommands share."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ndst_app.cliflags import finite_float

__all__ = ["UserError", "dirs", "finite", "limit_and_target_args", "positive"]

finite = finite_float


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


def limit_and_target_args(p: argparse.ArgumentParser) -> None:
    from ndst_app.limits import MAX_DISTANCE_M, MAX_DURATION_S, MAX_LAPS, budget_arg

    limit = p.add_mutually_exclusive_group(required=True)
    limit.add_argument(
        "--duration",
        type=budget_arg(float, MAX_DURATION_S, " s"),
        metavar="S",
        help=f"seconds to drive (at most {MAX_DURATION_S:g})",
    )
    limit.add_argument(
        "--laps",
        type=budget_arg(int, MAX_LAPS, ""),
        metavar="N",
        help=f"laps of a closed track (at most {MAX_LAPS})",
    )
    limit.add_argument(
        "--distance",
        type=budget_arg(float, MAX_DISTANCE_M, " m"),
        metavar="M",
        help=f"metres to drive (at most {MAX_DISTANCE_M:g})",
    )
    target = p.add_mutually_exclusive_group()
    target.add_argument(
        "--target-speed",
        type=finite,
        metavar="V",
        help="constant target speed, m/s (default: the track's speed zones, else 20)",
    )
    target.add_argument(
        "--target-profile",
        metavar="random[:SEED]|guided[:SEED]",
        help="random: targets of 12-30 m/s in 200-450 m zones (a fifth: 2-4 km at 28-34 m/s), "
        "with stops and launches; guided: the guided take's programme laid over the track "
        "(fast stretches before the long straights, stops on straights, zones of 12-25 m/s)",
    )
