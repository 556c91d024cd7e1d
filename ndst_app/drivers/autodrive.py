"""Autodrive specs -> drivers: a scripted expert's style or a keyboard persona.

`style-b:accel=1.4` is a `ScriptedDriver` (analog commands from a style), and
`persona:calm:throttle_duty=0.3` a `PersonaDriver` (key states through the app's ramps). Both
`ndst-app record --autodrive SPEC` and `ndst-app drive --policy scripted:SPEC` take either.
"""

from __future__ import annotations

from ndst_app.config import VehicleConfig
from ndst_app.drivers.persona import PersonaDriver, is_persona_spec, parse_persona
from ndst_app.drivers.scripted import ScriptedDriver, parse_style
from ndst_app.sim.track import Track


def validate_autodrive(spec: str) -> None:
    """Raise ValueError (one line) for a spec neither a style nor a persona."""
    if is_persona_spec(spec):
        parse_persona(spec)
    else:
        parse_style(spec)


def autodrive_label(spec: str) -> str:
    """A folder-safe short name: `style-b`, `persona-calm`."""
    if is_persona_spec(spec):
        return "persona-" + spec.split(":")[1]
    return spec.split(":")[0]


def make_autodriver(
    spec: str, track: Track, vehicle: VehicleConfig, dt_s: float, seed: int = 0
) -> ScriptedDriver | PersonaDriver:
    if is_persona_spec(spec):
        return PersonaDriver(track, parse_persona(spec), vehicle, dt_s, seed)
    return ScriptedDriver(track, parse_style(spec), vehicle, dt_s, seed)
