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

A finite run (`predicted_idle_ticks`) is shorter than the steady state suggests: it starts with
the first chunk's wait (startup, not idle) and a full queue, and it ends part-way through a
cycle, before that cycle's wait. Exactly, per request k with q_k actions queued (q_0 = 0):

- while the chunk computes, e_k = min(q_k, D) actions execute and D - e_k ticks are idle
  (k >= 1; none if the run's last action comes within those q_k);
- on arrival the chunk covers the H steps from the request on, so the queue holds H - e_k;
- the next request goes out at once if H - e_k <= q0 (q_{k+1} = H - e_k), otherwise after
  H - e_k - q0 more actions (q_{k+1} = q0).

From q_1 = min(H, q0) (or H at g = 1) the q_k settle within two requests into a cycle of one
or two requests, which gives the steady-state fractions above; `predicted_idle_ticks` sums
the recurrence over the chunks of a run of N actions (about N / (H / 2) steps).
"""

from __future__ import annotations

import math

import numpy as np

from policy.types import ActionChunk, Observation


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


def predicted_idle_ticks(
    n_actions: int, latency_s: float, threshold: float, chunk_size: int, fps: float
) -> int:
    """Idle ticks (queue empty, after the first chunk arrived) of a run that ends with its
    `n_actions`-th action, by the recurrence in the module docstring."""
    if n_actions < 0 or chunk_size <= 0 or not 0.0 <= threshold <= 1.0:
        raise ValueError(f"bad run: {n_actions} actions, H = {chunk_size}, g = {threshold}")
    h, d = chunk_size, delay_ticks(latency_s, fps)
    q0 = math.floor(threshold * h + 1e-9)
    if d == 0:
        return 0  # every answer executes on the tick it was asked for
    done = idle = 0
    q = 0  # queued when request k goes out; request 0's wait is the startup
    first = True
    while done < n_actions:
        e = min(q, d)
        if not first and done + q < n_actions:
            idle += d - e  # the queue ran dry before the answer
        done += e
        queue = h - e  # on arrival
        if queue <= q0:
            q = queue  # the next request goes out at once
        else:
            done += queue - q0
            q = q0
        first = False
    return idle


class LinePolicy:
    """A reference policy for the limit: action k of a chunk = state + (k + 1) * `step` (SO-100
    units per action; scalar or (6,)), so the arm follows one fixed line whatever the latency
    and only the schedule decides the idle ticks."""

    name = "line"
    cameras: tuple[str, ...] = ()
    needs_cubes = False

    def __init__(self, step: float | np.ndarray = 0.01, chunk_size: int = 50) -> None:
        self.step = np.asarray(step, dtype=float)
        self.chunk_size = chunk_size

    def infer(self, obs: Observation) -> ActionChunk:
        k = np.arange(1, self.chunk_size + 1)[:, None]  # (H, 1)
        return ActionChunk(obs.timestep, obs.state + k * self.step, obs.task)

    def reset(self) -> None:
        pass
