"""The Driver protocol shared by scripted, human and neural drivers."""

from __future__ import annotations

from typing import Protocol

from ndst_app.types import Control, Observation


class Driver(Protocol):
    """Anything that can drive one car: reset between drives, act once per control step."""

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> Control: ...
