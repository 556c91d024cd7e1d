"""A minimal terminal progress bar (stderr), so long CLI jobs show where they are."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, TextIO


class ProgressBar:
    """`bar.update(done)`; redraws at most 5 times a second; `close()` ends the line."""

    def __init__(
        self, total: float, label: str = "", unit: str = "", stream: TextIO | None = None
    ) -> None:
        total = float(total)
        if not math.isfinite(total):
            raise ValueError(f"a progress bar needs a finite total, got {total}")
        self.total = max(total, 1e-9)
        self.label = label
        self.unit = unit
        self.stream = stream or sys.stderr
        self._start = time.monotonic()
        self._last_draw = 0.0
        self.done = 0.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, done: float, note: str = "") -> None:
        # A NaN would print as "nan/100" and make every later estimate NaN: keep the last.
        self.done = done if math.isfinite(done) else self.done
        now = time.monotonic()
        # A terminal gets a live bar; a log file gets a line every 10 s.
        interval = 0.2 if self._tty else 10.0
        if now - self._last_draw >= interval or done >= self.total:
            self._last_draw = now
            self._draw(note)

    def _draw(self, note: str) -> None:
        frac = max(0.0, min(1.0, self.done / self.total))
        elapsed = time.monotonic() - self._start
        # Before the first progress there is no estimate: say so instead of "eta nan".
        eta = f"{elapsed * (1 - frac) / frac:4.0f}s" if frac > 0 else "   ?s"
        bar = "#" * int(frac * 30)
        text = (
            f"\r{self.label} [{bar:<30}] {frac * 100:5.1f}% "
            f"{self.done:.0f}/{self.total:.0f}{self.unit} {elapsed:5.0f}s eta {eta} {note}"
        )
        self.stream.write(text[:160].ljust(100) if self._tty else text[1:].rstrip() + "\n")
        self.stream.flush()

    def close(self, note: str = "") -> None:
        self._draw(note)
        if self._tty:
            self.stream.write("\n")
        self.stream.flush()


class EpochBars:
    """Training progress (`nn.fit.Progress`) as bars: one for feature caching, one per epoch.
    The one adapter the CLI's train-baseline and personalize and `reproduce` share."""

    def __init__(self, label: str = "", losses: bool = False) -> None:
        self.label = label
        self.losses = losses  # show train loss and speed too, not only the validation loss
        self.bar: ProgressBar | None = None
        self.key = ""

    def __call__(self, p: Any) -> None:
        key = "features" if p.stage == "features" else f"epoch {p.epoch}/{p.epochs}"
        if key != self.key:
            self.close()
            self.key = key
            label = f"{self.label} {key}" if self.label else key
            self.bar = ProgressBar(p.batches, label=label, unit=" batches")
        val = "-" if p.val_loss is None else f"{p.val_loss:.4f}"
        if self.losses:
            loss = "-" if p.train_loss is None else f"{p.train_loss:.4f}"
            note = f"train {loss} val {val} {p.samples_per_s:.0f}/s"
        else:
            note = "" if p.val_loss is None else f"val {val}"
        assert self.bar is not None
        self.bar.update(p.batch, note)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
