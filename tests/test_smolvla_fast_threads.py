"""`ThreadChooser`'s schedule on synthetic call times [s]: which thread count it runs each
call on, when it probes the other count, and how a follower takes its leader's hints. The
choosers wired into a real (tiny) SmolVLA are tested in test_smolvla_fast.py."""

from __future__ import annotations

from policy.smolvla.fast.threads import ThreadChooser


def _drive(c: ThreadChooser, times: dict[int, float], calls: int) -> list[int]:
    picks = []
    for _ in range(calls):
        n = c.pick()
        picks.append(n)
        c.record(n, times[n])
    return picks


def test_thread_chooser_tries_both_then_keeps_the_faster_and_reprobes() -> None:
    c = ThreadChooser("denoise step", many=2, probe_every=4, probe_max=16)
    picks = _drive(c, {2: 0.030, 1: 0.045}, 40)  # a quiet CPU: two threads win
    assert picks[:2] == [2, 1] and c.best == 2
    probes = [i for i, n in enumerate(picks) if n == 1][1:]
    assert len(probes) >= 2 and probes[1] - probes[0] > 4  # a losing probe backs off
    assert "denoise step 2 threads (2: 30 ms, 1: 45 ms)" == c.summary()
    c.record(c.pick(), 0.300)  # one call with stolen CPU: not a reason to switch
    assert c.best == 2
    _drive(c, {2: 0.300, 1: 0.060}, 3)  # another process takes a core: 2 threads 5x slower
    assert c.best == 1  # noticed at once from the current choice's own times
    _drive(c, {2: 0.030, 1: 0.045}, 40)  # the core is free again: found by a later probe
    assert c.best == 2


def test_thread_chooser_on_a_quiet_cpu_probes_one_thread_only_every_probe_max_calls() -> None:
    c = ThreadChooser("vision", many=2, probe_every=4, probe_max=32)
    picks = _drive(c, {2: 0.45, 1: 0.85}, 100)  # full-size vision tower, quiet host [s]
    probes = [i for i, n in enumerate(picks) if n == 1]
    assert probes[0] == 1  # both tried first
    gaps = [b - a for a, b in zip(probes, probes[1:], strict=False)]
    assert len(gaps) == 3 and min(gaps) > 30, gaps  # 4 calls of 100 on the slower count
    _drive(c, {2: 0.45, 1: 0.30}, 33)  # 1 thread got faster (the 2-thread time did not move)
    assert c.best == 1  # the safety-net probe found it


def test_thread_chooser_on_one_thread_keeps_probing_for_a_freed_core() -> None:
    c = ThreadChooser("vision", many=2, probe_every=4, probe_max=16)
    picks = _drive(c, {2: 2.0, 1: 1.0}, 60)  # another process holds a core: 1 thread wins
    probes = [i for i, n in enumerate(picks) if n == 2][1:]
    assert [b - a for a, b in zip(probes, probes[1:], strict=False)][:3] == [9, 17, 17]
    _drive(c, {2: 0.45, 1: 1.0}, 17)  # the core is free again
    assert c.best == 2


def test_thread_chooser_after_flipping_to_one_thread_retries_all_after_probe_every() -> None:
    c = ThreadChooser("denoise step", many=2, probe_every=4, probe_max=32)
    _drive(c, {2: 0.030, 1: 0.045}, 50)  # quiet: two threads, a probe of one now and then
    # a core is taken: the two-thread times pass the one-thread estimate and the choice flips
    # after two calls; the first re-try of two threads comes 4 calls later, not at once
    assert _drive(c, {2: 0.300, 1: 0.060}, 8) == [2, 2, 1, 1, 1, 1, 2, 1]


def test_a_follower_probes_only_when_its_leader_leans_the_other_way() -> None:
    leader = ThreadChooser("denoise step", many=2, probe_every=4, probe_max=16)
    vision = ThreadChooser("vision", many=2, probe_every=4, probe_max=128, follow=leader)
    _drive(leader, {2: 0.030, 1: 0.045}, 10)  # quiet: the denoise step leans to 2 threads
    assert leader.leaning() == 2
    assert _drive(vision, {2: 0.30, 1: 0.56}, 100) == [2] * 100  # no probe of 1 at all
    _drive(leader, {2: 0.300, 1: 0.060}, 3)  # a core is taken: the denoise step flips
    assert leader.leaning() == 1
    # 1 thread is tried at once; it loses to the stale 2-thread estimate (0.30 s) until two
    # slow 2-thread calls have replaced it, then the vision tower stays on 1 thread
    assert _drive(vision, {2: 0.60, 1: 0.50}, 6) == [1, 2, 2, 1, 1, 1]
    _drive(leader, {2: 0.030, 1: 0.045}, 40)  # the core is free again; its probe finds out
    assert leader.leaning() == 2
    picks = _drive(vision, {2: 0.30, 1: 0.56}, 10)
    assert 2 in picks[:4] and set(picks[picks.index(2) :]) == {2}  # within probe_every calls


def test_a_follower_that_disagrees_with_its_leader_backs_off_and_has_a_safety_net() -> None:
    leader = ThreadChooser("denoise step", many=2, probe_every=4, probe_max=16)
    small = ThreadChooser("vision", many=2, probe_every=4, probe_max=64, follow=leader)
    _drive(leader, {2: 0.030, 1: 0.045}, 10)  # the leader leans to 2 threads
    times = {2: 0.235, 1: 0.132}  # 256 px images: the vision tower is faster on 1 thread
    _drive(small, times, 3)
    small.samples[1].extend([0.132] * 3)  # it once found 1 thread faster (a safety-net probe)
    picks = _drive(small, times, 60)
    probes = [i for i, n in enumerate(picks) if n == 2]
    gaps = [b - a for a, b in zip(probes, probes[1:], strict=False)]
    assert small.best == 1 and gaps == [9, 17], gaps  # losing probes back off: 4, 8, 16 calls
    lone = ThreadChooser("vision", many=2, probe_max=64, follow=ThreadChooser("x", many=2))
    picks = _drive(lone, {2: 0.30, 1: 0.20}, 70)  # the leader has no opinion yet
    assert picks.index(1) == 64  # the safety net tries 1 thread anyway


def test_thread_chooser_probes_with_several_calls_and_takes_their_median() -> None:
    c = ThreadChooser("denoise step", many=2, probe_every=3, probe_calls=3)
    for n, t in ((2, 0.05), (1, 0.04), (1, 0.04)):  # try both, then stay on the faster
        assert c.pick() == n
        c.record(n, t)
    for t in (0.03, 0.20, 0.03):  # the probe: three calls on two threads, one of them slowed
        assert c.pick() == 2
        c.record(2, t)
    assert c.best == 2 and c.estimate_s(2) == 0.03


def test_thread_chooser_on_one_thread_has_no_choice() -> None:
    c = ThreadChooser("vision", many=1)
    for _ in range(5):
        assert c.pick() == 1
        c.record(1, 0.1)
    assert c.summary() == "vision 1 thread (1: 100 ms)"
