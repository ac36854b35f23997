"""Sharing the CPU between training and the viewer that renders beside it (``vidnerf train --view``): a lock
taken in turn, a budget of the viewer's share of the time, and the image width that fits it. Pure Python, no
rendering: :mod:`pipeline.viewer` uses them."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class FairLock:
    """A lock granted in the order it was asked for. ``threading.Lock`` is not: the training loop, which releases
    it after a step and asks again at once, mostly wins it back from a render waiting since (one preview waited
    5.4 s). Here a render's chunk waits one step at most, and a step one chunk."""

    def __init__(self):
        self._turn = threading.Condition()
        self._tickets = self._serving = 0

    def __enter__(self) -> "FairLock":
        with self._turn:
            ticket, self._tickets = self._tickets, self._tickets + 1
            self._turn.wait_for(lambda: self._serving == ticket)
        return self

    def __exit__(self, *_) -> None:
        with self._turn:
            self._serving += 1
            self._turn.notify_all()


class RenderBudget:
    """Keeps rendering to ``share`` of the time (a token bucket): rendering spends seconds, the clock earns
    ``share`` of a second a second, up to ``burst`` seconds saved; a paced chunk starts only out of debt. Over
    any span of T seconds rendering takes at most share T + burst + one chunk."""

    def __init__(self, share: float, burst: float = 2.0, clock: Callable[[], float] = time.perf_counter):
        if not 0 < share < 1:
            raise ValueError(f"the viewer's share of the time must be in (0, 1), not {share}")
        self.share, self.burst, self.clock = share, burst, clock
        self._saved, self._at = burst, clock()

    def _earn(self) -> None:
        now = self.clock()
        self._saved, self._at = min(self.burst, self._saved + self.share * (now - self._at)), now

    def wait_seconds(self) -> float:
        """Seconds until a paced chunk may start (0: now)."""
        self._earn()
        return 0.0 if self._saved > -1e-9 else -self._saved / self.share  # (rounding: a paid debt is 0)

    def spend(self, seconds: float) -> None:
        self._earn()
        self._saved -= seconds


def live_width(full_width: int, aspect: float, seconds_per_ray: float, seconds: float, minimum: int) -> int:
    """The width, a multiple of 16 in [``minimum``, ``full_width``], of the image that takes about ``seconds``
    to render at ``seconds_per_ray`` (the last render's): during training a resting camera's image is sized to
    be refreshed often within the viewer's share of the time, as the model gets faster to render."""
    if seconds_per_ray <= 0:
        return full_width
    width = math.sqrt(seconds / seconds_per_ray * aspect)
    return int(max(minimum, min(full_width, width // 16 * 16)))
