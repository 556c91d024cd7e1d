"""The Baseline Driving Model: the authors' PilotNet variant with a speed input."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ndst_app.nn.preprocess import InputConfig

SPEED_NORM_MPS = 40.0  # the authors divided speed by 40 (about the car's top speed) in the net


def _conv_out(size: int, kernel: int, stride: int) -> int:
    """Output length of a 'valid' convolution."""
    out = (size - kernel) // stride + 1
    if out < 1:
        raise ValueError(f"BDM: input of {size} px is too small for a {kernel}x{kernel} conv")
    return out


class BDM(nn.Module):
    """Image (N, 3, H, W) in [-1, 1] + speed (N,) m/s -> (N, 3) scaled actions.

    conv1 24 5x5 s2 -> conv2 36 5x5 s2 -> conv3 64 5x5 s2 (all valid) -> conv4 64 3x3 same
    -> conv5 64 3x3 same, ReLU. flatten(conv5) -> Dense 100; speed / 40 -> Dense 50;
    concat -> Dense 50 -> Dense 10 -> Dense 3 (linear). conv4 and conv5 keep conv3's shape,
    which is what lets the PB's road features be the element-wise sum conv3 + conv5.
    """

    def __init__(self, input_cfg: InputConfig | None = None) -> None:
        super().__init__()
        self.input_cfg = input_cfg or InputConfig()
        h, w = self.input_cfg.height_px, self.input_cfg.width_px
        for _ in range(3):
            h, w = _conv_out(h, 5, 2), _conv_out(w, 5, 2)
        self.feature_shape: tuple[int, int, int] = (64, h, w)
        self.road_features_size: int = 64 * h * w

        self.conv1 = nn.Conv2d(3, 24, 5, stride=2)
        self.conv2 = nn.Conv2d(24, 36, 5, stride=2)
        self.conv3 = nn.Conv2d(36, 64, 5, stride=2)
        self.conv4 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv5 = nn.Conv2d(64, 64, 3, padding=1)
        self.fc_image = nn.Linear(self.road_features_size, 100)
        self.fc_speed = nn.Linear(1, 50)
        self.fc1 = nn.Linear(150, 50)
        self.fc2 = nn.Linear(50, 10)
        self.head = nn.Linear(10, 3)
        # channels_last is measurably faster for these small convs on CPU, in training and
        # in single-frame driving; `to_tensor` produces inputs in the same layout.
        self.to(memory_format=torch.channels_last)

    def forward(self, image: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        return self.forward_with_features(image, speed)[0]

    def forward_with_features(
        self, image: torch.Tensor, speed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (scaled actions (N, 3), road features (N, 64*h*w) = flatten(conv3 + conv5))."""
        x = F.relu(self.conv1(image))
        x = F.relu(self.conv2(x))
        c3 = F.relu(self.conv3(x))
        c5 = F.relu(self.conv5(F.relu(self.conv4(c3))))
        # flatten in NCHW order whatever the memory format, so features and fc_image weights
        # mean the same thing in training and driving.
        image_vec = torch.flatten(c5, 1)
        road = torch.flatten(c3 + c5, 1)
        speed_in = speed.reshape(-1, 1).to(image_vec.dtype) / SPEED_NORM_MPS
        z = torch.cat([F.relu(self.fc_image(image_vec)), F.relu(self.fc_speed(speed_in))], dim=1)
        z = F.relu(self.fc1(z))
        z = F.relu(self.fc2(z))
        return self.head(z), road
