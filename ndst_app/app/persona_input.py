"""A keyboard persona at the browser's place: its keys go into the InputHub as messages.

So a test or benchmark drives the app through the whole human path (message parsing, the
controller's reading, the dead-man timeout, `HumanInput`'s ramps, the recorder's "human"
takes) with a repeatable stand-in for a person; nothing here needs a browser.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

from ndst_app.app.input import InputHub
from ndst_app.drivers.keyboard import Keys, codes_of
from ndst_app.drivers.persona import PersonaKeys
from ndst_app.types import Observation


class PersonaInput:
    """Sends one input message per control step, as input_js.py's script would."""

    def __init__(
        self,
        hub: InputHub,
        persona: PersonaKeys,
        client_id: int | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        client_id = hub.controller if client_id is None else client_id
        if client_id is None:
            raise ValueError("the input hub has no controlling tab to speak for")
        self.hub = hub
        self.persona = persona
        self.client_id = client_id
        self._wall = wall_clock
        self.reset()

    def reset(self) -> None:
        self.persona.reset()
        self._seq = 0
        self._ev_seq = 0
        self._ev_ms = 0.0
        self._codes: list[str] = []

    def send(self, obs: Observation) -> Keys:
        """Decide the keys for this step from `obs` and post them to the hub."""
        keys = self.persona.decide(obs)
        codes = codes_of(keys)
        now_ms = self._wall() * 1000.0
        if codes != self._codes:
            # The page counts key events, and stamps them, only when a key goes down or up.
            self._ev_seq += 1
            self._ev_ms = now_ms
            self._codes = codes
        self._seq += 1
        message = {
            "seq": self._seq,
            "keys": codes,
            "gp": None,
            "hidden": False,
            "ev_seq": self._ev_seq,
            "ev_ms": self._ev_ms,
            "ms": now_ms,
        }
        self.hub.update(self.client_id, json.dumps(message))
        return keys
