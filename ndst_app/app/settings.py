"""The app's configuration: where things live, how often the GUI hears from the loop."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ndst_app.app.input import RampConfig
from ndst_app.personalize_config import PersonalizeConfig


@dataclass(frozen=True)
class AppConfig:
    """Everything the app needs to start; `ndst-app serve` fills the folders, host, port and
    open_browser from its options, the rest are the defaults below."""

    sessions_dir: Path = Path("sessions")  # recordings, one folder per driver
    models_dir: Path = Path("models")  # baseline/ and personal/<driver>/<id>/
    host: str = "127.0.0.1"  # bind address; anything but loopback must be asked for
    port: int = 8080  # 0 picks a free port (tests)
    # The track the app opens with (the training circuit). personal-train was tried as the
    # default for a take and measured worse on the test tracks (docs/results.md).
    track: str = "circuit-train"
    driver: str = ""  # driver name filled in at start ("" asks the user)
    panel_image_hz: float = 6.0  # camera image sent to the GUI (JPEG)
    hud_hz: float = 10.0  # HUD (speed, bars, lap) refresh
    plot_hz: float = 10.0  # uPlot refresh of the speed and G-G plots
    # A/B's plots resend both cars' whole traces (a lap on a 5 m grid) each time: less often.
    ab_plot_hz: float = 4.0
    scene_hz: float = 20.0  # car poses and the chase camera
    coverage_hz: float = 1.0  # live coverage table while recording
    plot_window_s: float = 60.0  # time span of the speed plot
    plot_ahead_s: float = 15.0  # a guided take's targets ahead, in seconds at the current speed
    gg_quantum_mps2: float = 0.15  # G-G points are kept once per cell of this size
    # Silent input for this long = released (dead-man brake); the input hub waits longer
    # (4x the p95 or 1.5x the longest message interval, up to 3 s) for a late tab.
    input_timeout_s: float = 0.35
    silent_brake: float = 0.6  # brake applied while the input is silent (about 6 m/s^2)
    heartbeat_ms: int = 50  # browser input heartbeat period
    ab_distance_m: float = 0.0  # A/B drive length; 0 means one lap (or the whole open track)
    ab_timeout_s: float = 600.0  # an A/B drive that has not finished by then ends anyway
    autopilot_off_road_s: float = 3.0  # off the road this long ends the autopilot
    # Render the next frame of car 0 (while recording or a policy drives) and of A/B's car A in
    # processes of their own while the loop waits for the next step; off, the loop renders
    # every frame itself (one core).
    render_ahead: bool = True
    ramps: RampConfig = field(default_factory=RampConfig)  # keyboard ramps
    # What the Personalize button trains with (its tab can change epochs and the recipe).
    personalize: PersonalizeConfig = field(default_factory=PersonalizeConfig.app)
    open_browser: bool = True  # open the URL in the default browser once serving
    warm_up_models: bool = True  # import torch and load the baseline in the background
    # "Log to Rerun": "web" serves Rerun's web viewer on rerun_web_port (a link in the panel),
    # "spawn" opens the native viewer (needs a display), "save" writes an .rrd in rerun_dir.
    rerun_target: str = "web"
    rerun_web_port: int = 9090  # Rerun's web viewer (its data stream uses gRPC port 9876)
    rerun_dir: Path = Path("runs/rerun")  # where "save" writes live-<time>.rrd
    rerun_image_every: int = 4  # camera frames to Rerun every this many steps (5 Hz)

    @property
    def loopback(self) -> bool:
        from ndst_app.app.address import is_loopback

        return is_loopback(self.host)
