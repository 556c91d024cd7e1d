"""The one image preprocessing and action scaling shared by training and driving.

Every path that feeds a network (baseline training, feature caching, the PB's training, the
neural driver) goes through `crop_resize` then `to_tensor`, so a model never sees pixels
prepared differently from the ones it learned on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np
import torch

from ndst_app.jsonvalues import finite_number, short_repr

MAX_PIXELS = 10_000  # an image side a card may give (the camera renders 320x160)


def _card_numbers(cls: type, data: dict[str, Any], what: str) -> dict[str, int | float]:
    """The fields of a frozen dataclass read from a card entry; each must be a number."""
    if not isinstance(data, dict):
        raise ValueError(f"{what}: expected an object, got {type(data).__name__}")
    values: dict[str, Any] = {}
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name not in data:
            # A missing field must not silently fall back to a default: a model trained with
            # another crop would then be fed the wrong pixels without any error.
            raise ValueError(f"{what}: missing field '{f.name}'")
        value = data[f.name]
        if finite_number(value) is None:
            # 1e400 or a 400-digit integer is a number to JSON and an overflow to torch.
            raise ValueError(
                f"{what}: field '{f.name}' must be a finite number, got {short_repr(value)}"
            )
        values[f.name] = value
    return values


@dataclass(frozen=True)
class InputConfig:
    """Which part of the camera image the networks see, and at what size.

    The crop starts just above the horizon (row ~70 of the 320x160 render) and keeps the road
    down to the bonnet, like the authors' band just below the horizon. It is resized to the
    classic PilotNet 200x66 rather than the authors' 160x160: a BDM prototype with this input
    drove a full unseen lap well (docs/design.md, "Camera and network input"), and 200x66 costs
    about half as much per frame as 160x160 in both the live loop and training.
    """

    source_width_px: int = 320  # width of the rendered camera image (CameraConfig.width_px)
    source_height_px: int = 160  # height of the rendered camera image (CameraConfig.height_px)
    crop_top_px: int = 66  # first source row kept, just above the horizon
    crop_bottom_px: int = 160  # one past the last source row kept
    width_px: int = 200  # network input width after the resize
    height_px: int = 66  # network input height after the resize

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"InputConfig.{f.name} must be an integer, got {value!r}")
        if self.source_width_px <= 0 or self.source_height_px <= 0:
            raise ValueError("InputConfig: source size must be positive")
        if not 0 <= self.crop_top_px < self.crop_bottom_px <= self.source_height_px:
            raise ValueError(
                f"InputConfig: crop rows {self.crop_top_px}:{self.crop_bottom_px} do not fit "
                f"a source of height {self.source_height_px}"
            )
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("InputConfig: network input size must be positive")

    def to_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InputConfig:
        """Inverse of `to_dict`; raises ValueError naming a missing or invalid field."""
        values = _card_numbers(cls, data, "input_config")
        if any(int(v) != v for v in values.values()):
            raise ValueError(f"input_config: sizes must be whole numbers, got {values}")
        if any(abs(v) > MAX_PIXELS for v in values.values()):
            # A network of such an input would be allocated before anything else is checked.
            raise ValueError(f"input_config: sizes must be at most {MAX_PIXELS} pixels")
        return cls(**{k: int(v) for k, v in values.items()})


def crop_resize(images: np.ndarray, cfg: InputConfig) -> np.ndarray:
    """Crop the road band and resize it to the network size.

    images: (H, W, 3) or (N, H, W, 3) uint8 RGB at the source size.
    Returns (height_px, width_px, 3) or (N, height_px, width_px, 3) uint8, matching the input.
    """
    images = np.asarray(images)
    single = images.ndim == 3
    batch = images[None] if single else images
    expected = (cfg.source_height_px, cfg.source_width_px, 3)
    if batch.ndim != 4 or tuple(batch.shape[1:]) != expected:
        raise ValueError(
            f"crop_resize: expected (H, W, 3) or (N, H, W, 3) with H, W = "
            f"{cfg.source_height_px}, {cfg.source_width_px} (InputConfig source size), "
            f"got shape {tuple(images.shape)}"
        )
    if batch.dtype != np.uint8:
        raise ValueError(f"crop_resize: expected uint8 RGB, got dtype {batch.dtype}")
    out = np.empty((batch.shape[0], cfg.height_px, cfg.width_px, 3), dtype=np.uint8)
    for i, image in enumerate(batch):
        band = image[cfg.crop_top_px : cfg.crop_bottom_px]
        # INTER_AREA averages source pixels, so thin lane markings survive the downscale
        # instead of aliasing in and out from frame to frame.
        out[i] = cv2.resize(band, (cfg.width_px, cfg.height_px), interpolation=cv2.INTER_AREA)
    return out[0] if single else out


def to_tensor(batch_uint8: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) or (H, W, 3) uint8 -> (N, 3, H, W) float32 in [-1, 1], channels_last.

    Each image is min-max stretched to 0..255 then mapped by x / 127.5 - 1, as the authors
    did; this removes global brightness and contrast differences between frames. A constant
    image (no contrast to stretch) becomes all zeros rather than dividing by zero.
    """
    arr = np.asarray(batch_uint8)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ValueError(
            f"to_tensor: expected (N, H, W, 3) uint8, got shape {arr.shape} dtype {arr.dtype}"
        )
    arr = np.ascontiguousarray(arr)
    if not arr.flags.writeable:  # e.g. a read-only memmap; torch wants writable memory
        arr = arr.copy()
    # Min and max on the uint8 pixels in numpy are ~100x cheaper than on the float tensor.
    flat = arr.reshape(len(arr), -1)
    lo = flat.min(axis=1).astype(np.float32)
    span = flat.max(axis=1).astype(np.float32) - lo
    constant = span == 0
    # (x - lo) * 255 / span / 127.5 - 1, folded into one in-place multiply-add.
    gain = np.where(constant, 0.0, 2.0 / np.maximum(span, 1.0)).astype(np.float32)
    offset = np.where(constant, 0.0, -1.0 - lo * gain).astype(np.float32)
    x = torch.from_numpy(arr).float()
    x.mul_(torch.from_numpy(gain).view(-1, 1, 1, 1)).add_(
        torch.from_numpy(offset).view(-1, 1, 1, 1)
    )
    # NHWC storage seen as NCHW is exactly the channels_last layout: no copy needed.
    return x.permute(0, 3, 1, 2)


def adjust_brightness(batch_uint8: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The authors' augmentation: HSV value channel x (1 + U(-0.5, 0.15)), one draw per image.

    Note that `to_tensor`'s min-max stretch undoes a pure scale of V almost exactly (only the
    clipping at 255 and rounding survive), so this changes little after normalisation; it is
    kept for fidelity and off by default.
    """
    out = np.empty_like(batch_uint8)
    factors = 1.0 + rng.uniform(-0.5, 0.15, size=len(batch_uint8))
    for i, (image, factor) in enumerate(zip(batch_uint8, factors, strict=True)):
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        v = hsv[..., 2].astype(np.float32) * float(factor)
        hsv[..., 2] = np.clip(v, 0, 255).astype(np.uint8)
        out[i] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return out


# (steering, throttle, brake) as the car applies them: full lock either way, pedals 0 to 1.
ACTION_LOW = np.array([-1.0, 0.0, 0.0])
ACTION_HIGH = np.array([1.0, 1.0, 1.0])


@dataclass(frozen=True)
class ActionScale:
    """Per-channel factors applied to (steering, throttle, brake) targets before the MSE.

    The authors scaled the targets because raw steering on their big curves is tiny (about
    0.011): unscaled, its error barely registers next to throttle and brake and the network
    learns to drive straight. Networks therefore output scaled actions; `unscale` turns a
    prediction back into commands. The factors used are stored in every model card.
    """

    steering: float = 10.0  # multiplier on the steering target ([-1, 1], +1 = full left)
    throttle: float = 1.0  # multiplier on the throttle target ([0, 1])
    brake: float = 1.0  # multiplier on the brake target ([0, 1])

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"ActionScale.{f.name} must be a positive number, got {value}")

    def as_array(self) -> np.ndarray:
        return np.array([self.steering, self.throttle, self.brake], dtype=np.float32)

    def scale(self, actions: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Raw (..., 3) actions -> scaled, for numpy arrays or torch tensors."""
        return actions * self._factors_like(actions)

    def unscale(self, pred: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Scaled (..., 3) network outputs -> raw actions, for numpy arrays or torch tensors."""
        return pred / self._factors_like(pred)

    def _factors_like(self, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        if x.shape[-1] != 3:
            raise ValueError(f"ActionScale: expected (..., 3) actions, got shape {tuple(x.shape)}")
        factors = self.as_array()
        if isinstance(x, torch.Tensor):
            return torch.from_numpy(factors).to(device=x.device, dtype=x.dtype)
        dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32
        return factors.astype(dtype)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionScale:
        """Inverse of `to_dict`; raises ValueError naming a missing or invalid field."""
        values = _card_numbers(cls, data, "action_scale")
        return cls(**{k: float(v) for k, v in values.items()})
