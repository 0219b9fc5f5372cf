"""`ActionQueue`: stale drop, aggregation by name, the request threshold, instruction tags."""

from __future__ import annotations

import numpy as np
import pytest

from policy.runtime.queue import (
    AGGREGATE_FUNCTIONS,
    ActionQueue,
    MergeReport,
    UnknownAggregateError,
    get_aggregate,
)
from policy.types import ActionChunk


def chunk(start: int, values: list[float] | np.ndarray, instruction: str = "pick") -> ActionChunk:
    """A chunk whose action k is `values[k]` on every joint."""
    v = np.asarray(values, dtype=float)
    return ActionChunk(start, np.repeat(v[:, None], 6, axis=1), instruction)


def contents(q: ActionQueue) -> dict[int, float]:
    ts, actions, _ = q.planned()
    assert np.all(actions == actions[:, :1])  # every joint carries the same value here
    return {int(t): float(a[0]) for t, a in zip(ts, actions, strict=True)}


@pytest.mark.parametrize(
    ("start", "n", "current", "kept", "stale"),
    [
        (0, 5, 0, [0, 1, 2, 3, 4], 0),  # nothing executed yet
        (0, 5, 2, [2, 3, 4], 2),  # two timesteps already executed
        (3, 5, 2, [3, 4, 5, 6, 7], 0),  # chunk starts ahead of the current timestep
        (0, 5, 5, [], 5),  # arrived after all of it was due
        (0, 5, 9, [], 5),
    ],
)
def test_merge_drops_executed_timesteps(
    start: int, n: int, current: int, kept: list[int], stale: int
) -> None:
    q = ActionQueue("pick")
    report = q.merge(chunk(start, list(range(start, start + n))), current)
    assert report == MergeReport(True, len(kept), 0, stale)
    assert list(contents(q)) == kept
    assert [contents(q)[t] for t in kept] == [float(t) for t in kept]  # values stay on their step
    assert q.counters.stale_dropped == stale


@pytest.mark.parametrize(
    ("name", "w_new"),
    [("weighted_average", 0.7), ("latest_only", 1.0), ("average", 0.5), ("conservative", 0.3)],
)
def test_each_aggregate_combines_only_the_overlap(name: str, w_new: float) -> None:
    q = ActionQueue("pick", aggregate=name)
    q.merge(chunk(0, [10.0] * 5), 0)  # old: steps 0..4
    report = q.merge(chunk(2, [20.0] * 5), 1)  # new: steps 2..6, step 0 already executed
    assert report == MergeReport(True, 2, 3, 0)
    blended = (1 - w_new) * 10.0 + w_new * 20.0
    assert contents(q) == pytest.approx(
        {1: 10.0, 2: blended, 3: blended, 4: blended, 5: 20.0, 6: 20.0}
    )
    assert q.counters.overlaps_aggregated == 3
    assert q.counters.stale_dropped == 1  # step 0 was never popped


@pytest.mark.slow  # importing lerobot's async configs pulls in torch
def test_registry_matches_lerobot_weights() -> None:
    from lerobot.async_inference.configs import AGGREGATE_FUNCTIONS as LEROBOT

    assert set(AGGREGATE_FUNCTIONS) == set(LEROBOT)
    old, new = np.full(6, 2.0), np.full(6, 5.0)
    for name, fn in AGGREGATE_FUNCTIONS.items():
        np.testing.assert_allclose(fn(old, new), LEROBOT[name](old, new))


def test_unknown_aggregate_lists_the_valid_names() -> None:
    with pytest.raises(UnknownAggregateError, match="weighted_average, latest_only"):
        get_aggregate("median")
    q = ActionQueue("pick")
    with pytest.raises(UnknownAggregateError, match="conservative"):
        q.aggregate = "max"
    assert q.aggregate == "weighted_average"


@pytest.mark.parametrize(
    ("queued", "chunk_size", "g", "expected"),
    [
        (0, 50, 0.0, True),  # sync: only an empty queue asks
        (1, 50, 0.0, False),
        (35, 50, 0.7, True),  # 35 / 50 = 0.7 <= 0.7
        (36, 50, 0.7, False),
        (25, 50, 0.5, True),
        (26, 50, 0.5, False),
        (50, 50, 1.0, True),  # g = 1: always
        (45, 50, 0.9, True),
    ],
)
def test_should_request_at_the_threshold(
    queued: int, chunk_size: int, g: float, expected: bool
) -> None:
    q = ActionQueue("pick")
    if queued:
        q.merge(chunk(0, [0.0] * queued), 0)
    assert q.should_request(chunk_size, g) is expected


def test_chunks_for_another_instruction_are_ignored_and_counted() -> None:
    q = ActionQueue("pick red")
    q.merge(chunk(0, [1.0] * 4, "pick red"), 0)
    assert q.merge(chunk(0, [9.0] * 4, "pick blue"), 0) == MergeReport(False, 0, 0, 0)
    assert contents(q) == {0: 1.0, 1: 1.0, 2: 1.0, 3: 1.0}
    assert q.counters.chunks_rejected == 1 and q.counters.chunks_merged == 1


def test_clear_drops_everything_and_switches_the_tag() -> None:
    q = ActionQueue("pick red")
    q.merge(chunk(0, [1.0] * 4, "pick red"), 0)
    q.clear("pick blue")
    assert len(q) == 0 and q.pop(0) is None
    assert not q.merge(chunk(0, [1.0] * 4, "pick red"), 0).accepted  # a late chunk, ignored
    assert q.merge(chunk(0, [2.0] * 4, "pick blue"), 0).accepted
    assert contents(q) == {0: 2.0, 1: 2.0, 2: 2.0, 3: 2.0}


def test_pop_in_order_then_none() -> None:
    q = ActionQueue("pick")
    q.merge(chunk(0, [0.0, 1.0, 2.0, 3.0]), 0)
    t, a = q.pop(0)
    assert t == 0 and a.shape == (6,) and a[0] == 0.0
    a[:] = 99.0  # a copy: the queue is not changed through it
    assert [q.pop(t)[0] for t in (1, 2)] == [1, 2]  # type: ignore[index]
    popped = q.pop(5)  # step 3 is past: dropped as stale
    assert popped is None and q.counters.stale_dropped == 1


def test_pop_returns_a_future_action_rather_than_stalling() -> None:
    q = ActionQueue("pick")
    q.merge(chunk(4, [4.0, 5.0]), 0)
    assert q.pop(0)[0] == 4  # type: ignore[index]


def test_a_gap_is_refused() -> None:
    q = ActionQueue("pick")
    q.merge(chunk(0, [0.0] * 3), 0)
    with pytest.raises(ValueError, match="gap"):
        q.merge(chunk(5, [0.0] * 3), 0)
    q.check_invariant()


def reference_merge(
    queue: dict[int, np.ndarray], c: ActionChunk, current: int, name: str
) -> dict[int, np.ndarray]:
    """lerobot's algorithm with dicts (keeps queued steps the chunk does not cover)."""
    fn = AGGREGATE_FUNCTIONS[name]
    out = {t: a for t, a in queue.items() if t >= current}
    for k, a in enumerate(c.actions):
        t = c.start_timestep + k
        if t >= current:
            out[t] = fn(out[t], a) if t in out else a
    return out


def contiguous(ts: np.ndarray) -> bool:
    """Timesteps with no gap and no repeat, in order (an empty queue has none)."""
    return bool(np.all(np.diff(ts) == 1))


def test_contiguous_sees_a_gap_a_repeat_and_disorder() -> None:
    """Positive control for the check below: it fails on a queue that is not contiguous."""
    assert contiguous(np.array([3, 4, 5])) and contiguous(np.array([7]))
    for bad in ([3, 4, 6], [3, 3, 4], [4, 3]):
        assert not contiguous(np.array(bad))


@pytest.mark.parametrize("name", sorted(AGGREGATE_FUNCTIONS))
def test_random_schedules_match_the_reference_and_stay_contiguous(name: str) -> None:
    rng = np.random.default_rng(0)
    q, ref, current = ActionQueue("pick", name), {}, 0
    spans = 0  # checks where the queue held two or more steps (a gap could have shown)
    for _ in range(200):
        if rng.random() < 0.3:  # a chunk from an observation at or before `current`
            start = current - int(rng.integers(0, 8))
            if ref:  # the observation came after the queue's start (one request in flight)
                start = max(start, min(ref))
            c = ActionChunk(max(start, 0), rng.normal(size=(int(rng.integers(1, 12)), 6)), "pick")
            q.merge(c, current)
            ref = reference_merge(ref, c, current, name)
        popped = q.pop(current)
        ref = {t: a for t, a in ref.items() if t >= current}
        if popped is None:
            assert not ref
        else:
            t, a = popped
            assert t == min(ref) and np.allclose(a, ref.pop(t))
            current = t + 1
        ts, actions, _ = q.planned()
        assert contiguous(ts), ts
        spans += len(ts) >= 2
        assert [int(t) for t in ts] == sorted(ref)
        assert np.allclose(actions, np.array([ref[t] for t in sorted(ref)]).reshape(-1, 6))
        q.check_invariant()
    assert spans > 100  # of 200 steps: the contiguity check had queues to look at
