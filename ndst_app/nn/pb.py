"""The Personalized Block, and the BDM + PB pair as one driving policy."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ndst_app.nn.bdm import BDM
from ndst_app.nn.preprocess import ActionScale, crop_resize, to_tensor


class PB(nn.Module):
    """The paper's four inputs -> (N, 3) scaled personalised actions.

    BDM action (3, scaled) -> Dense 100; road features -> Dense 500; current speed (raw m/s)
    -> Dense 100; goal speed - current speed (m/s) -> Dense 100; concat 800 -> Dense 200
    -> Dropout 0.2 -> Dense 100 -> Dense 3 (linear); ReLU on every hidden layer. Speeds are
    fed raw, as the authors did; nothing else (no history) is added.

    Option, not the authors': `lookahead_size` > 0 adds a fifth input, the road's curvature
    ahead from the track map (`sim.lookahead`), through its own Dense 100 (concat 900).
    Option, not the authors': `road_dropout` drops that share of the road path's 500 units in
    training (none when driving). The road path holds 3.5 M of the PB's weights and a take
    is one road: without it the PB learns that road's pictures, and on a road it never saw
    its pedal was farther from its driver's than the BDM's (scripts/pb_transfer.py).
    """

    def __init__(
        self,
        road_features_size: int,
        dropout: float = 0.2,
        lookahead_size: int = 0,
        road_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0 <= road_dropout < 1:
            raise ValueError(f"PB: road_dropout must be in [0, 1), got {road_dropout}")
        self.road_dropout = float(road_dropout)
        self.road_features_size = int(road_features_size)
        self.lookahead_size = int(lookahead_size)
        if self.lookahead_size < 0:
            raise ValueError(f"PB: lookahead_size must be >= 0, got {lookahead_size}")
        self.fc_action = nn.Linear(3, 100)
        self.fc_road = nn.Linear(self.road_features_size, 500)
        self.fc_speed = nn.Linear(1, 100)
        self.fc_speed_error = nn.Linear(1, 100)
        self.fc_lookahead = nn.Linear(self.lookahead_size, 100) if self.lookahead_size else None
        self.fc1 = nn.Linear(800 + (100 if self.lookahead_size else 0), 200)
        self.dropout = nn.Dropout(dropout)
        self.fc2 = nn.Linear(200, 100)
        self.head = nn.Linear(100, 3)

    def forward(
        self,
        bdm_action: torch.Tensor,
        road_features: torch.Tensor,
        speed: torch.Tensor,
        speed_error: torch.Tensor,
        lookahead: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.head(self.hidden(bdm_action, road_features, speed, speed_error, lookahead))

    def hidden(
        self,
        bdm_action: torch.Tensor,
        road_features: torch.Tensor,
        speed: torch.Tensor,
        speed_error: torch.Tensor,
        lookahead: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The (N, 100) activations the linear head reads (see `refit_pb_head`)."""
        dtype = self.fc_road.weight.dtype
        parts = [
            F.relu(self.fc_action(bdm_action.to(dtype))),
            F.dropout(
                F.relu(self.fc_road(road_features.to(dtype))), self.road_dropout, self.training
            ),
            F.relu(self.fc_speed(speed.reshape(-1, 1).to(dtype))),
            F.relu(self.fc_speed_error(speed_error.reshape(-1, 1).to(dtype))),
        ]
        if self.fc_lookahead is not None:
            if lookahead is None:
                raise ValueError("this PB reads the road ahead: give it the look-ahead input")
            parts.append(
                F.relu(self.fc_lookahead(lookahead.reshape(-1, self.lookahead_size).to(dtype)))
            )
        z = self.dropout(F.relu(self.fc1(torch.cat(parts, dim=1))))
        return F.relu(self.fc2(z))


class NDST(nn.Module):
    """A frozen BDM with an optional PB on top: the policy the neural driver runs.

    The BDM's parameters have requires_grad off and it stays in eval mode even when the pair
    is put in train mode, so nothing done through this module can change it.
    """

    def __init__(
        self,
        bdm: BDM,
        pb: PB | None,
        bdm_scale: ActionScale,
        pb_scale: ActionScale | None = None,
    ) -> None:
        super().__init__()
        if pb is not None and pb.road_features_size != bdm.road_features_size:
            raise ValueError(
                f"NDST: PB expects {pb.road_features_size} road features, "
                f"the BDM gives {bdm.road_features_size}"
            )
        self.bdm = bdm.requires_grad_(False).eval()
        self.pb = pb.eval() if pb is not None else None
        self.bdm_scale = bdm_scale
        self.pb_scale = pb_scale or bdm_scale

    def train(self, mode: bool = True) -> NDST:
        super().train(mode)
        self.bdm.eval()
        return self

    @property
    def lookahead_size(self) -> int:
        """How many look-ahead values the PB reads (0: none, the paper's PB)."""
        return self.pb.lookahead_size if self.pb is not None else 0

    def forward(
        self,
        image: torch.Tensor,
        speed: torch.Tensor,
        target_speed: torch.Tensor,
        lookahead: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> (BDM scaled actions, PB scaled actions or None without a PB)."""
        bdm_action, road = self.bdm.forward_with_features(image, speed)
        if self.pb is None:
            return bdm_action, None
        speed = speed.reshape(-1)
        error = target_speed.reshape(-1) - speed
        return bdm_action, self.pb(bdm_action, road, speed, error, lookahead)

    def predict_frame(
        self,
        image_rgb: np.ndarray,
        speed_mps: float,
        target_speed_mps: float,
        lookahead: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One camera frame (source-size uint8 RGB) -> raw (steering, throttle, brake) arrays
        from the BDM and the PB (None without a PB), unscaled but not clipped. `lookahead`:
        the PB's (size,) road-ahead input, for a PB trained with it."""
        ahead = None if lookahead is None else np.asarray(lookahead)[None]
        bdm, pb = self.predict_frames(image_rgb[None], [speed_mps], [target_speed_mps], ahead)
        return bdm[0], None if pb is None else pb[0]

    def predict_frames(
        self,
        images_rgb: np.ndarray,
        speeds_mps: Sequence[float],
        targets_mps: Sequence[float],
        lookahead: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, H, W, 3) frames in one forward pass -> raw (N, 3) BDM and PB actions (PB None
        without a PB); `lookahead` (N, size) for a PB trained with it."""
        x = to_tensor(crop_resize(np.asarray(images_rgb), self.bdm.input_cfg))
        speed = torch.tensor(list(speeds_mps), dtype=torch.float32)
        target = torch.tensor(list(targets_mps), dtype=torch.float32)
        ahead = None if lookahead is None else torch.as_tensor(lookahead, dtype=torch.float32)
        with torch.inference_mode():
            bdm_action, pb_action = self(x, speed, target, ahead)
        bdm_raw = self.bdm_scale.unscale(bdm_action.numpy())
        pb_raw = None if pb_action is None else self.pb_scale.unscale(pb_action.numpy())
        return bdm_raw, pb_raw
