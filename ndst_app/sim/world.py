"""One or more cars on a track, stepped at a fixed control rate with physics substeps.

The world owns the vehicle states, the camera renderer and the bookkeeping a driver or a
recorder needs (station, lane offset, laps, off-road). Cars do not collide: several cars
exist so that an A/B comparison can drive two policies over the same road at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ndst_app.config import WorldConfig
from ndst_app.sim import vehicle
from ndst_app.sim.targets import ConstantTarget, TargetProfile
from ndst_app.sim.track import Track
from ndst_app.types import Control, Observation


@dataclass
class _Car:
    state: vehicle.VehicleState
    profile: TargetProfile
    start_station_m: float
    station_m: float = 0.0
    road_offset_m: float = 0.0
    progress_m: float = 0.0  # signed distance driven along the track since reset
    frame: int = 0
    off_road: bool = False


class World:
    """Cars on a track. `step(controls)` advances every car by one control period."""

    def __init__(
        self,
        track: Track,
        config: WorldConfig | None = None,
        n_cars: int = 1,
        profiles: Sequence[TargetProfile] | None = None,
    ) -> None:
        if n_cars < 1:
            raise ValueError("a world needs at least one car")
        self.track = track
        self.config = config or WorldConfig()
        profiles = (
            list(profiles) if profiles is not None else [ConstantTarget() for _ in range(n_cars)]
        )
        if len(profiles) != n_cars:
            raise ValueError(f"{n_cars} cars need {n_cars} target profiles, got {len(profiles)}")
        self._renderer = None
        if self.config.render:
            # Imported here so that physics-only worlds never load pybullet.
            from ndst_app.sim.render import Renderer

            self._renderer = Renderer(track, self.config.camera)
        self._cars = [_Car(vehicle.initial_state(0, 0, 0), p, 0.0) for p in profiles]
        for i in range(n_cars):
            self.reset(i)

    # -- lifecycle ----------------------------------------------------------------------------
    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def n_cars(self) -> int:
        return len(self._cars)

    def reset(
        self,
        car: int = 0,
        station_m: float = 0.0,
        offset_m: float | None = None,
        speed_mps: float = 0.0,
    ) -> Observation:
        """Place a car on the track (default: the start, in the driving lane, at rest)."""
        off = self.track.lane_offset_m if offset_m is None else offset_m
        x, y, h = (float(v) for v in self.track.pose_at(station_m, off))
        c = self._cars[car]
        c.state = vehicle.initial_state(x, y, h, speed_mps)
        c.start_station_m = float(self.track.wrap(station_m))
        c.station_m, c.road_offset_m = c.start_station_m, off
        c.frame = 0
        self._update_road_state(c)
        # After the projection: at the start line it may land a hair behind station 0, which
        # must not count as driving backwards.
        c.progress_m = 0.0
        c.profile.reset()
        return self.observe(car)

    def reset_to_road(self, car: int = 0) -> Observation:
        """Put a car back on the lane centre at its nearest station, at rest, keeping laps."""
        c = self._cars[car]
        progress, frame = c.progress_m, c.frame
        x, y, h = (float(v) for v in self.track.pose_at(c.station_m, self.track.lane_offset_m))
        c.state = vehicle.initial_state(x, y, h, 0.0)
        c.road_offset_m = self.track.lane_offset_m
        self._update_road_state(c)
        c.progress_m, c.frame = progress, frame
        return self.observe(car)

    # -- stepping -----------------------------------------------------------------------------
    def step(self, controls: Sequence[Control] | Control) -> list[Observation]:
        """Apply one command per car for one control period; return the new observations."""
        if isinstance(controls, Control):
            controls = [controls]
        if len(controls) != self.n_cars:
            raise ValueError(f"expected {self.n_cars} controls, got {len(controls)}")
        cfg = self.config
        for c, u in zip(self._cars, controls, strict=True):
            u = u.clipped()
            for _ in range(cfg.physics_substeps):
                c.state = vehicle.step(cfg.vehicle, c.state, u, cfg.physics_dt_s)
            c.frame += 1
            self._update_road_state(c)
        return [self.observe(i) for i in range(self.n_cars)]

    def _update_road_state(self, c: _Car) -> None:
        s = c.state
        wheels = vehicle.wheel_positions(self.config.vehicle, s)
        xs = np.array([s.x_m] + [w[0] for w in wheels])
        ys = np.array([s.y_m] + [w[1] for w in wheels])
        stations, offsets = self.track.project(xs, ys, hint_station_m=c.station_m)
        new_station = float(stations[0])
        delta = new_station - c.station_m
        if self.track.closed:
            # The shortest way round: a wrap past the start line is forward progress.
            delta = (
                delta + self.track.length_m / 2
            ) % self.track.length_m - self.track.length_m / 2
        c.progress_m += delta
        c.station_m, c.road_offset_m = new_station, float(offsets[0])
        # Only the edges count: an open track's ends are where a drive starts and stops.
        c.off_road = bool((np.abs(offsets[1:]) > self.track.half_width_m).any())

    # -- queries ------------------------------------------------------------------------------
    def laps(self, car: int = 0) -> int:
        c = self._cars[car]
        return max(0, math.floor(c.progress_m / self.track.length_m)) if self.track.closed else 0

    def progress_m(self, car: int = 0) -> float:
        return self._cars[car].progress_m

    def at_end(self, car: int = 0) -> bool:
        """An open track's end is near (one car length before the last station)."""
        c = self._cars[car]
        return not self.track.closed and c.station_m >= self.track.length_m - 5.0

    def render(self, car: int = 0, width_px: int | None = None, height_px: int | None = None):
        if self._renderer is None:
            return None
        s = self._cars[car].state
        return self._renderer.render(s.x_m, s.y_m, s.yaw_rad, width_px, height_px)

    def vehicle_state(self, car: int = 0) -> vehicle.VehicleState:
        return self._cars[car].state

    def observe(self, car: int = 0) -> Observation:
        c = self._cars[car]
        s = c.state
        t_s = c.frame * self.config.dt_s
        target = c.profile.target(c.progress_m, c.station_m, t_s, s.speed_mps)
        return Observation(
            frame=c.frame,
            t_s=t_s,
            image=self.render(car),
            speed_mps=s.speed_mps,
            vx_mps=s.vx_mps,
            vy_mps=s.vy_mps,
            ax_mps2=s.ax_mps2,
            ay_mps2=s.ay_mps2,
            yaw_rate_rps=s.yaw_rate_rps,
            x_m=s.x_m,
            y_m=s.y_m,
            yaw_rad=s.yaw_rad,
            station_m=c.station_m,
            lateral_offset_m=float(self.track.lane_offset(c.road_offset_m)),
            road_offset_m=c.road_offset_m,
            target_speed_mps=float(target),
            lap=self.laps(car),
            off_road=c.off_road,
            steer_angle_rad=s.steer_rad,
            progress_m=c.progress_m,
        )
