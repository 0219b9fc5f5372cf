"""Value checks for what a browser sends: pure functions of a viser handle and a value.

`check_value(handle, value, policy)` returns the value as viser should store it or raises
`Refused(kind, reason)`: finite numbers within min/max (and the registered bounds), whole numbers
for int inputs, strings length-capped without control characters (and without `<` `>` unless
allowed), a dropdown value among its options, a bool for a checkbox, `true` for a click.
`check_pose` does the same for a gizmo (a bounded position [m], a unit quaternion wxyz).
`finite_in` is the same number check for code paths that do not come through a handle.

`app.classroom.inbound.InboundFilter` runs these on viser's event loop before viser changes
any state; `Refusal` values are the keys of its `rejections` counters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final

from viser._gui_handles import (
    GuiButtonGroupHandle,
    GuiButtonHandle,
    GuiCheckboxHandle,
    GuiDropdownHandle,
    GuiMultiSliderHandle,
    GuiNumberHandle,
    GuiRgbaHandle,
    GuiRgbHandle,
    GuiSliderHandle,
    GuiTextHandle,
    GuiVector2Handle,
    GuiVector3Handle,
    _GuiInputHandle,
)

DEFAULT_MAX_LEN: Final = 200  # [characters] per text input unless registered otherwise
DEFAULT_ABS_MAX: Final = 1e9  # |x| cap for a number input or vector without min/max
DEFAULT_POSE_ABS_MAX: Final = 100.0  # [m] per axis, a gizmo position without registered bounds
QUAT_NORM_TOL: Final = 1e-2  # | |q| - 1 | accepted for a gizmo orientation
_BIDI: Final = frozenset("\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")

type Allow = Any  # Callable[[int, handle], bool | str]; see app.classroom.inbound


class Refusal(StrEnum):
    """Why an inbound message (or part of it) was not applied; keys of `rejections`."""

    # one count per message and kind: `{"value": NaN, "removed": true}` counts prop and nonfinite
    PROP = "prop"  # a property other than `value` (update_cb, removed, ...): dropped
    MALFORMED = "malformed"  # uuid / name / updates of the wrong type
    DISABLED = "disabled"  # the input is disabled or hidden
    RIGHTS = "rights"  # `allow` said no
    TYPE = "type"  # wrong type or shape of value
    NONFINITE = "nonfinite"  # NaN or +-inf
    RANGE = "range"  # outside min/max or the registered bounds
    LENGTH = "length"  # text longer than its cap
    CONTROL = "control"  # control or bidi-override characters in text
    MARKUP = "markup"  # `<` or `>` in text that does not allow markup
    OPTION = "option"  # not one of the dropdown's / button group's options
    NO_POLICY = "no_policy"  # an input the stock client never sets this way (upload, progress)
    SEQUENCE = "sequence"  # a gizmo drag end without an accepted drag start
    BLOCKED = "blocked"  # a message kind the app never accepts (share tunnel, file upload)


@dataclass(frozen=True)
class HandlePolicy:
    """Per-handle settings (`InboundFilter.register`). `allow` replaces the filter's default;
    `bounds` are (lo, hi) per component in the handle's unit (a gizmo: parent frame [m]) and
    narrow the handle's own min/max; `max_len` [characters] caps a text input."""

    allow: Allow | None = None
    max_len: int | None = None
    bounds: tuple[tuple[float, float], ...] | None = None
    allow_markup: bool = False

    def __post_init__(self) -> None:
        if self.max_len is not None and self.max_len < 0:
            raise ValueError(f"max_len must be >= 0, got {self.max_len}")
        for lo, hi in self.bounds or ():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"bounds need finite lo <= hi, got {self.bounds}")


class Refused(Exception):
    """A value check failed: `kind` for the counters, `reason` for the person."""

    def __init__(self, kind: Refusal, reason: str) -> None:
        super().__init__(reason)
        self.kind, self.reason = kind, reason


def _real(value: Any, lo: float | None, hi: float | None, integer: bool, abs_max: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise Refused(Refusal.TYPE, f"expects a number, got {type(value).__name__}")
    try:
        x = float(value)
    except OverflowError:
        raise Refused(Refusal.RANGE, "number out of range") from None
    if not math.isfinite(x):
        raise Refused(Refusal.NONFINITE, "must be a finite number")
    if integer and not x.is_integer():
        raise Refused(Refusal.TYPE, "must be a whole number")
    lo_ = -abs_max if lo is None else lo
    hi_ = abs_max if hi is None else hi
    if not lo_ <= x <= hi_:
        raise Refused(Refusal.RANGE, f"must be within [{lo_:g}, {hi_:g}]")
    return int(x) if integer else x


def finite_in(value: Any, lo: float, hi: float, *, integer: bool = False) -> float:
    """`value` as a float (an int with `integer`) if it is a finite number in [lo, hi], else
    `Refused` (for values that reach an action without passing a checked handle)."""
    return _real(value, lo, hi, integer, DEFAULT_ABS_MAX)


def _bounds(
    n: int, lo: Any, hi: Any, policy: HandlePolicy
) -> list[tuple[float | None, float | None]]:
    """Per-component (lo, hi): the handle's min/max (scalar, per-component or None) narrowed by
    the registered bounds."""
    los = list(lo) if isinstance(lo, tuple | list) else [lo] * n
    his = list(hi) if isinstance(hi, tuple | list) else [hi] * n
    out: list[tuple[float | None, float | None]] = list(zip(los, his, strict=True))
    if policy.bounds is not None:
        if len(policy.bounds) not in (1, n):
            raise ValueError(f"bounds has {len(policy.bounds)} entries for {n} components")
        reg = policy.bounds * n if len(policy.bounds) == 1 else policy.bounds
        out = [
            (rl if a is None else max(a, rl), rh if b is None else min(b, rh))
            for (a, b), (rl, rh) in zip(out, reg, strict=True)
        ]
    return out


def _vector(value: Any, n: int, bounds: list, integer: bool, abs_max: float) -> tuple:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise Refused(Refusal.TYPE, f"expects {n} numbers")
    return tuple(
        _real(v, lo, hi, integer, abs_max) for v, (lo, hi) in zip(value, bounds, strict=True)
    )


def check_text(
    value: Any, max_len: int, multiline: bool = False, allow_markup: bool = False
) -> str:
    """`value` if it is a str of at most `max_len` characters, without control or bidi-override
    characters (tab and newline allowed when `multiline`) and without `<` `>` unless
    `allow_markup`; else `Refused`."""
    if not isinstance(value, str):
        raise Refused(Refusal.TYPE, f"expects text, got {type(value).__name__}")
    if len(value) > max_len:
        raise Refused(Refusal.LENGTH, f"at most {max_len} characters")
    allowed = "\n\t" if multiline else ""
    if any(
        ((ord(c) < 32 or 127 <= ord(c) < 160) and c not in allowed) or c in _BIDI for c in value
    ):
        raise Refused(Refusal.CONTROL, "control characters are not accepted")
    if not allow_markup and ("<" in value or ">" in value):
        raise Refused(Refusal.MARKUP, "the characters < and > are not accepted here")
    return value


def check_value(
    handle: _GuiInputHandle[Any],
    value: Any,
    policy: HandlePolicy = HandlePolicy(),
    max_len: int = DEFAULT_MAX_LEN,
) -> Any:
    """`value` as viser should store it for `handle`, or `Refused`. `max_len` [characters] is the
    default text cap (`policy.max_len` wins)."""
    props, current = handle._impl.props, handle._impl.value
    if isinstance(handle, GuiButtonHandle):
        if value is not True:
            raise Refused(Refusal.TYPE, "a click is the value true")
        return True
    if isinstance(handle, GuiCheckboxHandle):
        if not isinstance(value, bool):
            raise Refused(Refusal.TYPE, "expects true or false")
        return value
    if isinstance(handle, GuiSliderHandle | GuiNumberHandle):
        ((lo, hi),) = _bounds(1, props.min, props.max, policy)
        return _real(value, lo, hi, type(current) is int, DEFAULT_ABS_MAX)
    if isinstance(handle, GuiVector2Handle | GuiVector3Handle):
        n = len(current)
        b = _bounds(n, props.min, props.max, policy)
        return _vector(value, n, b, False, DEFAULT_ABS_MAX)
    if isinstance(handle, GuiMultiSliderHandle):
        n = len(current)
        integer = n > 0 and type(current[0]) is int
        out = _vector(value, n, _bounds(n, props.min, props.max, policy), integer, DEFAULT_ABS_MAX)
        if any(a > b for a, b in zip(out, out[1:], strict=False)):
            raise Refused(Refusal.RANGE, "the thumbs must be in order")
        return out
    if isinstance(handle, GuiRgbHandle | GuiRgbaHandle):
        n = len(current)
        return _vector(value, n, [(0, 255)] * n, True, 255)
    if isinstance(handle, GuiDropdownHandle | GuiButtonGroupHandle):
        if not isinstance(value, str) or value not in props.options:
            raise Refused(Refusal.OPTION, "not one of the options")
        return value
    if isinstance(handle, GuiTextHandle):
        cap = max_len if policy.max_len is None else policy.max_len
        return check_text(value, cap, bool(props.multiline), policy.allow_markup)
    raise Refused(Refusal.NO_POLICY, f"{type(handle).__name__} takes no value from a browser")


def check_pose(
    position: Any, wxyz: Any, policy: HandlePolicy = HandlePolicy()
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """A gizmo pose as viser should store it (position [m], unit wxyz), or `Refused`."""
    p = _vector(position, 3, _bounds(3, None, None, policy), False, DEFAULT_POSE_ABS_MAX)
    q = _vector(wxyz, 4, [(-2.0, 2.0)] * 4, False, 2.0)
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise Refused(Refusal.RANGE, "orientation must be a unit quaternion")
    return p, tuple(c / norm for c in q)  # type: ignore[return-value]


__all__ = [
    "DEFAULT_MAX_LEN",
    "HandlePolicy",
    "Refusal",
    "Refused",
    "check_pose",
    "check_text",
    "check_value",
    "finite_in",
]
