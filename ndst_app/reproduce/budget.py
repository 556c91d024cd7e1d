"""How much the experiment records, trains and drives: FULL (the paper's scale), QUICK, TINY."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Budget:
    """One size of the experiment. Distances are what each test drive covers."""

    name: str  # "full", "quick" or "tiny", written in the report
    sessions_per_style: int  # recordings per scripted style (step 1)
    session_s: float  # length of one recording, simulated seconds
    pb_epochs: int  # maximum PB epochs (step 2)
    pb_patience: int  # PB early stopping
    ndst_test_distance_m: float  # ndst-test drive at 20 m/s from 20 m/s
    straight_distance_m: float  # straight-10km drive at 30 m/s from standstill
    # Recordings alternate over these (the paper's ndst-train; the compact circuit adds
    # tighter curves and both turning directions in a short session).
    training_tracks: tuple[str, ...] = ("ndst-train", "circuit-train")
    baseline_samples: int = 90000  # --retrain-baseline: data set size
    baseline_epochs: int = 12  # --retrain-baseline: maximum epochs
    stall_s: float = 30.0  # a test drive standing still this long ends (a BDM that never
    # launches would otherwise sit out the whole time limit)
    time_slack_s: float = 120.0  # a test drive's time limit: distance at 5 m/s plus this
    pb_chunk_s: float = 10.0  # PB validation chunks (personalize's default)

    @property
    def samples_per_style(self) -> int:
        return int(self.sessions_per_style * self.session_s * 20)


# The lead's recipe (scripts/record_styles.py, scripts/evaluate_styles.py): 7 x 300 s per
# style, about 42k samples each (the paper: 41,321 and 37,673); ndst-test's first 6 km holds
# four curve exits; 4 km of straight is well past style A's 2.25 km to 30 m/s.
FULL = Budget("full", 7, 300.0, 40, 6, 6000.0, 4000.0)
# About ten minutes on 2 cores: 6k samples per style, one curve exit on ndst-test (the
# first 90-degree left ends at 1,364 m), and just enough straight for style A's launch.
QUICK = Budget(
    "quick",
    2,
    150.0,
    10,
    4,
    3000.0,
    3000.0,
    baseline_samples=12000,
    baseline_epochs=3,
)
# Tests only: every stage runs, no number means anything.
TINY = Budget(
    "tiny",
    1,
    10.0,
    1,
    1,
    200.0,
    200.0,
    training_tracks=("circuit-train",),
    baseline_samples=400,
    baseline_epochs=1,
    stall_s=10.0,
    time_slack_s=20.0,
    pb_chunk_s=4.0,  # a 10 s session still gives a validation chunk
)
BUDGETS = {b.name: b for b in (FULL, QUICK, TINY)}

# Where the style recordings start on ndst-train: before its two 2 km straights, the only
# stretches where the gentle style A gets near 30 m/s (the arcs cap a style at 0.75 x its
# target, and style A needs about 2 km from there). A 300 s session from station 0 would
# end before the first of them.
NDST_TRAIN_STARTS_M = (4200.0, 7000.0)


def style_recording(i: int, tracks: tuple[str, ...]) -> tuple[str, int, float]:
    """Recording i of a style: (track, seed of driver and random:SEED targets, start station).
    The same for every style, so A and B see the same roads and target sequences."""
    track = tracks[i % len(tracks)]
    start = NDST_TRAIN_STARTS_M[(i // len(tracks)) % 2] if track == "ndst-train" else 0.0
    return track, 100 * i + 7, start
