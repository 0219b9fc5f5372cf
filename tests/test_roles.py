"""Roles: spectators watch, one driver at a time, a teacher unlocked by passcode."""

from __future__ import annotations

import pytest

from app.classroom.roles import AccessConfig, AccessControl, NotAllowed, Right, Role


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def access(clock: Clock) -> AccessControl:
    a = AccessControl(AccessConfig(passcode="4242", loopback=False, idle_timeout_s=60), clock)
    for c in (1, 2, 3):
        a.connect(c)
    return a


def test_spectator_cannot_drive_or_teach(access: AccessControl) -> None:
    assert access.role(1) is Role.SPECTATOR
    with pytest.raises(NotAllowed, match="Request control"):
        access.require(1, Right.DRIVE)
    with pytest.raises(NotAllowed, match="teacher"):
        access.require(1, Right.TEACH)


def test_one_driver_at_a_time_and_hand_over(access: AccessControl) -> None:
    assert access.request_control(1)
    assert not access.request_control(2)
    access.require(1, Right.DRIVE)
    with pytest.raises(NotAllowed, match="browser 1 is driving"):
        access.require(2, Right.DRIVE)
    access.hand_over(1, 2)
    assert access.role(2) is Role.DRIVER and access.role(1) is Role.SPECTATOR
    with pytest.raises(NotAllowed):
        access.hand_over(1, 3)
    access.release(2)
    assert access.driver is None


def test_idle_timeout_releases_the_seat(access: AccessControl, clock: Clock) -> None:
    access.request_control(1)
    clock.t += 59
    access.require(1, Right.DRIVE)  # driving refreshes the timer
    clock.t += 59
    assert access.driver == 1
    clock.t += 2
    assert access.driver is None
    assert access.request_control(2)


def test_disconnect_releases_control(access: AccessControl) -> None:
    access.request_control(3)
    access.disconnect(3)
    assert access.driver is None


def test_teacher_passcode_and_wrong_ones_slowed_down(access: AccessControl, clock: Clock) -> None:
    assert not access.unlock_teacher(1, "0000")
    with pytest.raises(NotAllowed, match="try again"):
        access.unlock_teacher(1, "4242")  # locked out for 2 s, even with the right code
    clock.t += 2.1
    assert not access.unlock_teacher(1, "1111")
    clock.t += 3.0  # 2^2 = 4 s now
    with pytest.raises(NotAllowed):
        access.unlock_teacher(1, "4242")
    clock.t += 1.1
    assert access.unlock_teacher(1, "4242")
    assert access.role(1) is Role.TEACHER
    access.request_control(2)
    assert access.request_control(1)  # the teacher takes control
    access.end_turn(1)
    assert access.driver is None
    with pytest.raises(NotAllowed):
        access.end_turn(2)


def test_passcode_required_off_loopback() -> None:
    with pytest.raises(ValueError, match="passcode"):
        AccessConfig(passcode=None, loopback=False)
    local = AccessControl(AccessConfig(passcode=None, loopback=True))
    local.connect(7)
    assert local.open_access and local.role(7) is Role.TEACHER
    local.require(7, Right.TEACH)


def test_instruction_limits(access: AccessControl, clock: Clock) -> None:
    with pytest.raises(ValueError, match="limit is 200"):
        access.check_instruction(1, "x" * 201)
    for _ in range(12):
        access.check_instruction(1, "put the red cube in the bin")
    with pytest.raises(NotAllowed, match="a minute"):
        access.check_instruction(1, "put the red cube in the bin")
    access.check_instruction(2, "put the red cube in the bin")  # per client
    clock.t += 61
    access.check_instruction(1, "put the red cube in the bin")


def test_backoff_follows_the_address_across_reconnects(clock: Clock) -> None:
    """A wrong passcode locks out the address, not the connection: a new connection (a new
    client id) from the same address waits the same; another address does not."""
    a = AccessControl(AccessConfig(passcode="4242", loopback=False), clock)
    a.connect(1, "10.0.0.5")
    assert not a.unlock_teacher(1, "0000")
    a.disconnect(1)
    a.connect(2, "10.0.0.5")  # the same student, reconnected
    with pytest.raises(NotAllowed, match="try again in 2 s"):
        a.unlock_teacher(2, "4242")
    clock.t += 2.1
    assert not a.unlock_teacher(2, "1111")  # the second in a row: 4 s now
    a.disconnect(2)
    a.connect(3, "10.0.0.5")
    with pytest.raises(NotAllowed, match="try again in 4 s"):
        a.unlock_teacher(3, "4242")
    a.connect(4, "10.0.0.6")  # someone else is not slowed down by it
    assert a.unlock_teacher(4, "4242")


def test_wrong_passcodes_have_a_global_budget(clock: Clock) -> None:
    """Many addresses together get `global_failures_per_minute` wrong tries, then everyone
    waits for the minute to pass (a class cannot brute-force it from 30 machines)."""
    a = AccessControl(
        AccessConfig(passcode="4242", loopback=False, global_failures_per_minute=5), clock
    )
    for i in range(5):
        a.connect(i, f"10.0.0.{i}")
        assert not a.unlock_teacher(i, "0000")
    a.connect(99, "10.0.0.99")
    with pytest.raises(NotAllowed, match="on this server"):
        a.unlock_teacher(99, "4242")
    clock.t += 61
    assert a.unlock_teacher(99, "4242")


def test_disconnect_frees_per_client_state(access: AccessControl) -> None:
    access.check_instruction(1, "put the red cube in the bin")
    access.request_control(1)
    assert 1 in access.tracked_clients()
    access.disconnect(1)
    assert 1 not in access.tracked_clients()


def test_seat_listeners_hear_every_change(access: AccessControl, clock: Clock) -> None:
    heard: list[tuple[int | None, int | None]] = []
    access.on_seat_change(lambda old, new: heard.append((old, new)))
    access.request_control(1)
    access.hand_over(1, 2)
    access.release(2)
    access.request_control(3)
    clock.t += 61  # idle past the timeout: the seat expires when someone looks
    assert access.driver is None
    access.request_control(1)
    access.disconnect(1)
    assert heard == [(None, 1), (1, 2), (2, None), (None, 3), (3, None), (None, 1), (1, None)]


def test_an_oversized_or_odd_passcode_attempt_is_just_wrong(access: AccessControl) -> None:
    access.connect(5, "10.0.0.9")
    assert not access.unlock_teacher(5, "4242" + "x" * 10_000)
    assert access.role(5) is Role.SPECTATOR
