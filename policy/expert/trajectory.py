"""`JointPath`: joint-space waypoints timed at constant speed, for plans that are replanned often.

The scripted expert replans from the measured joints at every chunk, every few ticks under
asynchronous inference. A replan must then *continue* the motion in progress rather than
restart it. So the timing here depends only on where the arm is along the path, never on when
the move began:

- no ease-in: each segment starts at its cruise speed (the position servos smooth the step);
- a segment ending in a stop decelerates as a function of the distance left to it
  (speed ~ sqrt(distance), a constant deceleration), which a replan from a later point repeats;
- the jaw is one more joint with its own speed, so a grasp or release half done is resumed
  from the measured jaw, not restarted.

Time is measured in control ticks of 1 / CONTROL_HZ s; angles are [rad], speeds [rad/s].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.tabletop import CONTROL_HZ


@dataclass(frozen=True)
class PathTiming:
    """Speeds of a `JointPath`."""

    arm_speed: float = 1.6  # [rad/s] cruise speed of the fastest of the five body joints
    jaw_speed: float = 1.5  # [rad/s] cruise speed of the jaw
    stop_time: float = 0.12  # [s] cruise time before a stop at which deceleration begins
    min_speed: float = 0.1  # fraction of cruise kept at the very end (arrives in finite time)

    def __post_init__(self) -> None:
        if min(self.arm_speed, self.jaw_speed) <= 0 or self.stop_time < 0:
            raise ValueError(f"speeds must be > 0 and stop_time >= 0, got {self}")
        if not 0 < self.min_speed <= 1:
            raise ValueError(f"min_speed is a fraction in (0, 1], got {self.min_speed}")


@dataclass(frozen=True)
class _Segment:
    start: np.ndarray  # (6,) [rad]
    end: np.ndarray  # (6,) [rad]
    duration: float  # [s] at cruise speed (or the dwell time of a hold)
    stop: bool  # decelerate into `end`


class JointPath:
    """Waypoints from a start configuration (6,) [rad], sampled tick by tick."""

    def __init__(self, q0: np.ndarray, timing: PathTiming = PathTiming()) -> None:
        self.q = np.array(q0, dtype=np.float64)  # (6,) [rad] the last waypoint
        self.timing = timing
        self._segments: list[_Segment] = []

    def move(self, q: np.ndarray, stop: bool = True) -> None:
        """A straight joint-space line to `q` (6,) [rad] at cruise speed; `stop=False` passes
        through `q` without slowing down."""
        q = np.array(q, dtype=np.float64)
        dq = np.abs(q - self.q)  # (6,)
        t = self.timing
        duration = max(float(dq[:5].max()) / t.arm_speed, float(dq[5]) / t.jaw_speed)
        if duration > 0:
            self._segments.append(_Segment(self.q, q, duration, stop))
        self.q = q

    def hold(self, ticks: int) -> None:
        """Stay at the last waypoint for `ticks` control ticks."""
        if ticks > 0:
            self._segments.append(_Segment(self.q, self.q, ticks / CONTROL_HZ, False))

    @property
    def duration_s(self) -> float:
        """[s] to traverse the whole path (decelerations included)."""
        return len(self._sample(None)) / CONTROL_HZ

    def ticks(self, n: int) -> np.ndarray:
        """Targets (n, 6) [rad] for the next `n` ticks; the last waypoint is held after the end."""
        rows = self._sample(n)
        rows += [self.q] * (n - len(rows))
        return np.array(rows)

    def _sample(self, n: int | None) -> list[np.ndarray]:
        """Up to `n` (all if None) per-tick targets: one tick of progress each, at cruise
        speed, slowed near a stop to `sqrt(left / stop_time)` of cruise."""
        t = self.timing
        dt = 1.0 / CONTROL_HZ
        rows: list[np.ndarray] = []
        for seg in self._segments:
            s = 0.0  # [s] of cruise time done on this segment
            while s < seg.duration - 1e-9:
                left = seg.duration - s
                step = dt
                if seg.stop and t.stop_time > 0 and left < t.stop_time:
                    step = dt * max(t.min_speed, float(np.sqrt(left / t.stop_time)))
                s = min(seg.duration, s + step)
                rows.append(seg.start + (s / seg.duration) * (seg.end - seg.start))
                if n is not None and len(rows) >= n:
                    return rows
        return rows


__all__ = ["JointPath", "PathTiming"]
