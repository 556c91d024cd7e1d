"""`PersonalizeConfig`: the recipe and budget of one personalization, the one place its
options are defined. The CLI's `personalize` and `reproduce` flags are built from its fields
(ndst_app/cliflags.py), the app's job, benches and scripts derive theirs from its defaults.

Only the standard library at import: the CLI builds its flags from this module at every
start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

if TYPE_CHECKING:
    from ndst_app.analysis.training_rows import IntentConfig

__all__ = ["SATURATION_MODES", "PersonalizeConfig", "Saturation"]

# How the PB's loss treats a label at a bound of the range the car applies (nn/fit.py).
Saturation = Literal["off", "full", "all"]
SATURATION_MODES: tuple[str, ...] = get_args(Saturation)


@dataclass(frozen=True)
class PersonalizeConfig:
    """Budget and split of one personalization run."""

    epochs: int = 40  # maximum epochs
    patience_epochs: int = 6  # early stopping
    lr: float = 1e-4  # Adam learning rate (the authors' 1e-4)
    batch_size: int = 64  # the authors' batch size
    val_fraction: float = 0.2  # held out, as whole chunks of driving (the authors: 20 %)
    chunk_s: float = 10.0  # length of a validation chunk
    threads: int = 1  # torch threads: 1 beside the app's driving loop
    seed: int = 0  # initialisation, split and shuffling
    # Option, not the authors' (1 = their scaling): multiplies the throttle and brake targets
    # of the PB's MSE on top of the BDM's scale. A gentle style's approach to 30 m/s hangs on
    # throttle differences of 0.01, which at scale 1 are lost next to the x10 steering.
    longitudinal_scale: float = 1.0
    # After training, refit the PB's linear output layer by least squares with dropout off
    # (nn.train.refit_pb_head): removes the dropout train/drive shift, kept only if the
    # validation loss improves.
    head_refit: bool = True
    # Not the authors' (the default recipe; `paper()` turns it off): a fifth PB input, the
    # road's curvature ahead from the track map (sim/lookahead.py). Sessions must be on tracks
    # that load; driving then needs the track too (the CLI and the app give it).
    lookahead: bool = True
    # Not the authors' (default recipe): after early stopping has chosen the epoch count, train
    # again on every row, the validation chunks too (nn.train.train_pb).
    retrain_all_rows: bool = True
    # Not the authors' (default recipe): the PB learns the driver's intended pedal, the
    # throttle - brake averaged over this centred window (analysis/training_rows.py), not a
    # keyboard's on/off flicker; 0 trains on the recorded command.
    pedal_window_s: float = 1.0
    # Not the authors' (default recipe): the driver's own stops under a target > 0 train with
    # target 0, so that "standing, target 20" is never taught as "brake".
    waits_target_zero: bool = True
    # Not the authors' (default recipe): measure the driver's envelope (drivers/envelope.py)
    # into the card; driving then keeps the PB inside it, or inside what the BDM does.
    envelope: bool = True
    # Not the authors' (0 = their plain MSE): the training rows of rare situations (speed band
    # x pedal phase x road ahead, analysis/row_balance.py) are repeated in every epoch, a
    # band of c rows (c_max / c) ** this times (capped); validation rows never are.
    balance_strength: float = 0.0
    # Not the authors' (0 = their PB): dropout on the PB's road path in training (nn/pb.py),
    # so that what it learns from one road's pictures carries to roads it never saw.
    road_dropout: float = 0.0
    # Not the authors' (0 = the look-ahead reads its whole 400 m): the look-ahead reads only
    # the road within the driver's braking distance, planned at this share of their firm
    # deceleration (the envelope's; sim/lookahead.py says why). Needs the look-ahead and the
    # envelope.
    lookahead_braking_frac: float = 0.0
    # Not the authors' ("off" = their plain MSE; "full" is the default recipe): a PB prediction
    # past the range the car applies costs nothing where its label sits at that bound (full
    # throttle asked as 1.3 is full throttle; nn/fit.py). "full": at full pedal and full lock;
    # "all": at zero pedal too. A driver who never saturates trains exactly as with "off".
    saturation: Saturation = "full"
    # Not the authors' (default recipe; they trained on every row): the driver's excursions
    # off the road, with the seconds that led there and the way back (analysis/training_rows.py),
    # are left out of training and of the envelope, so a take where the person ran wide in a
    # curve does not teach the PB to.
    leave_out_excursions: bool = True

    def __post_init__(self) -> None:
        # One check for every caller: the CLI, reproduce, the app and scripts.
        for name in ("epochs", "patience_epochs", "batch_size", "threads"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name in ("lr", "chunk_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must be between 0 and 1, got {self.val_fraction}")
        if not self.longitudinal_scale > 0:
            raise ValueError(f"longitudinal_scale must be > 0, got {self.longitudinal_scale}")
        if not 0 <= self.balance_strength <= 1:
            raise ValueError(f"balance_strength must be in [0, 1], got {self.balance_strength}")
        if not 0 <= self.road_dropout < 1:
            raise ValueError(f"road_dropout must be in [0, 1), got {self.road_dropout}")
        if not 0 <= self.lookahead_braking_frac <= 1:
            raise ValueError(
                f"lookahead_braking_frac must be in [0, 1], got {self.lookahead_braking_frac}"
            )
        if self.lookahead_braking_frac > 0 and not (self.lookahead and self.envelope):
            raise ValueError("lookahead_braking_frac needs the look-ahead and the envelope on")
        if self.saturation not in SATURATION_MODES:
            modes = ", ".join(SATURATION_MODES)
            raise ValueError(f"saturation must be one of {modes}, got {self.saturation!r}")
        if not self.pedal_window_s >= 0:
            raise ValueError(f"pedal_window_s must be >= 0, got {self.pedal_window_s}")

    @classmethod
    def paper(cls, **changes: Any) -> PersonalizeConfig:
        """The authors' method: four inputs, one training run, the recorded labels, no
        envelope (the default of `reproduce`; `personalize --paper`)."""
        return cls(
            **{
                "lookahead": False,
                "retrain_all_rows": False,
                "pedal_window_s": 0.0,
                "waits_target_zero": False,
                "envelope": False,
                "balance_strength": 0.0,
                "road_dropout": 0.0,
                "lookahead_braking_frac": 0.0,
                "saturation": "off",
                "leave_out_excursions": False,
                **changes,
            }
        )

    @classmethod
    def app(cls, **changes: Any) -> PersonalizeConfig:
        """The app's Personalize: the default recipe on a budget of a minute or two for a
        five-minute take, on one torch thread (the driving loop keeps the other core)."""
        return cls(**{"epochs": 15, "patience_epochs": 4, "threads": 1, **changes})

    @property
    def intent(self) -> IntentConfig:
        from ndst_app.analysis.training_rows import IntentConfig

        return IntentConfig(
            pedal_window_s=self.pedal_window_s, waits_target_zero=self.waits_target_zero
        )

    @property
    def excursion_margins(self) -> IntentConfig | None:
        """How excursions off the road are left out of training and coverage (None: they are
        kept)."""
        return self.intent if self.leave_out_excursions else None
