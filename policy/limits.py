"""The single-worker limit of asynchronous chunked inference (issue 4), in closed form.

One worker; a chunk of H actions requested when `queue / H <= g` arrives D = ceil(L * fps)
control ticks later (step-locked latency). Timesteps count executed actions, so while the arm
holds nothing goes stale. Then, in the steady state:

- no idle ticks when D <= floor(g * H) and D <= H / 2 (the request goes out in time and each
  chunk covers the next inference);
- sync (g = 0): every cycle waits D ticks, then executes H actions;
- g >= 0.5 past the limit: requests go out back to back and each adds H / 2 new actions per
  latency on average, so a fraction 1 - H / (2 D) of ticks is idle;
- g < 0.5 past the limit (D > q0 = floor(g H)): each cycle executes H - q0 actions in
  H - 2 q0 + D ticks.
"""

from __future__ import annotations

import math


def delay_ticks(latency_s: float, fps: float) -> int:
    """Control ticks a result takes to arrive: ceil(L * fps), with float noise forgiven."""
    if latency_s < 0 or fps <= 0:
        raise ValueError(f"need latency_s >= 0 [s] and fps > 0 [Hz], got {latency_s}, {fps}")
    return math.ceil(latency_s * fps - 1e-9)


def predicted_idle_fraction(
    latency_s: float, threshold: float, chunk_size: int, fps: float
) -> float:
    """Steady-state share of control ticks with an empty queue (the first chunk's wait excluded)."""
    h, d = chunk_size, delay_ticks(latency_s, fps)
    q0 = math.floor(threshold * h + 1e-9)
    if threshold == 0.0:
        return d / (d + h)
    if d <= q0 and 2 * d <= h:
        return 0.0
    if threshold >= 0.5:
        return 1.0 - h / (2 * d)
    return (d - q0) / (h - 2 * q0 + d)


def predicted_actions_per_s(
    latency_s: float, threshold: float, chunk_size: int, fps: float
) -> float:
    """Steady-state actions executed per second of sim time [1/s]."""
    return fps * (1.0 - predicted_idle_fraction(latency_s, threshold, chunk_size, fps))
