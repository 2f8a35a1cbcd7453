"""The NIS as a health signal: how often the model cannot explain the strut forces (issue 17).

Each estimator step whose normalised innovation squared exceeds the outlier gate
(``[estimator] nis_gate``, chi-square with 4 degrees of freedom at 99.9 %: 18.5) is an
outlier: its gain is shrunk.  A model that fits gates about 0.1 % of steps (the gate's own
tail) plus the real outliers (kerbs, potholes).  When it gates many more, the model is
missing something the struts see (strut friction, body inertia): the estimates may still be
usable, but they are no longer what the filter's standard deviations say.

Rules:

* the gated fraction over a window is (outliers counted in it) / (steps counted in it), from
  the estimator's cumulative counters sampled at any rate (the diagnostics' 1 Hz, or
  ``rt analyze``'s records); no step in the window: NaN (not judged);
* above :data:`INADEQUATE_FRAC` (5 %) over :data:`WINDOW_S` (10 s) the model is declared
  **inadequate** for that stretch of the drive; over a whole drive, when the drive's
  fraction is above it.

5 % is fifty times the gate's own false-alarm rate and what the friction-free independent
drives stay under (0.4-9.5 %, most under 5 %); the simulator's drives with strut friction
gate 28-49 % (issue 17's figures).
"""
from __future__ import annotations

import math
from collections import deque

__all__ = ["INADEQUATE_FRAC", "WINDOW_S", "GatedFraction", "windowed_fraction"]

INADEQUATE_FRAC = 0.05
WINDOW_S = 10.0


class GatedFraction:
    """The gated fraction over the last ``window_s``, fed the cumulative (steps, outliers)."""

    def __init__(self, window_s: float = WINDOW_S, threshold: float = INADEQUATE_FRAC) -> None:
        if not (window_s > 0 and 0 < threshold < 1):
            raise ValueError(f"window_s {window_s} must be > 0 and threshold {threshold} in (0, 1)")
        self.window_s, self.threshold = window_s, threshold
        self._hist: deque[tuple[float, int, int]] = deque()
        self.fraction = math.nan

    def update(self, t_s: float, steps: int, outliers: int) -> float:
        h = self._hist
        if h and (steps < h[-1][1] or outliers < h[-1][2] or t_s < h[-1][0]):
            h.clear()                      # counters or clock started again: a new window
        h.append((t_s, steps, outliers))
        # keep the newest sample at or before the window's start as its reference
        while len(h) > 1 and h[1][0] <= t_s - self.window_s:
            h.popleft()
        t0, s0, o0 = h[0]
        self.fraction = (outliers - o0) / (steps - s0) if steps > s0 else math.nan
        return self.fraction

    @property
    def inadequate(self) -> bool:
        """Above the threshold (NaN, no steps yet: not judged, False)."""
        return self.fraction > self.threshold


def windowed_fraction(t_s, steps, outliers, window_s: float = WINDOW_S) -> list[float]:
    """:class:`GatedFraction` over a recorded run (``rt analyze``): one value per sample."""
    g = GatedFraction(window_s)
    return [g.update(float(t), int(s), int(o)) for t, s, o in zip(t_s, steps, outliers)]
