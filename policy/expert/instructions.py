"""Free-text instructions -> `TaskSpec`, by rules (no model, no hub).

Robust to case, punctuation, filler words, word order and synonyms (cube/block,
bin/box/basket/container, put/place/drop/move, on/onto/on top of). Text it cannot act on
raises `InstructionError`, whose message says why and lists what it can do; it never guesses.

    >>> parse_instruction("Put the RED block into the basket!")
    TaskSpec(name='pick_place', args=('red',))
"""

from __future__ import annotations

import re
from typing import Final

from scenes.tabletop import CUBE_COLORS
from scenes.tasks import TaskSpec

#: Phrasings it understands, shown whenever it refuses.
EXAMPLES: Final = (
    "put the red cube in the bin",
    "put the blue cube on its zone",
    "stack the green cube on the blue cube",
    "sort the cubes by colour",
)

ECHO_MAX_CHARS: Final = 60  # [characters] of the instruction quoted back in a refusal
BIN_WORDS: Final = frozenset({"bin", "box", "basket", "container", "bucket", "tray"})
CUBE_WORDS: Final = frozenset({"cube", "cubes", "block", "blocks", "one", "ones"})
ZONE_WORDS: Final = frozenset(
    {"zone", "zones", "area", "areas", "square", "squares", "pad", "pads", "spot", "spots"}
)
COLOUR_WORDS: Final = frozenset({"colour", "colours", "color", "colors", "matching", "coloured"})
ALL_WORDS: Final = frozenset({"each", "every", "all", "their"})
SORT_WORDS: Final = frozenset({"sort", "organise", "organize", "arrange"})
STACK_WORDS: Final = frozenset({"stack", "pile"})
#: Relation words after which the named cube is the bottom ("red on blue").
ON_WORDS: Final = frozenset({"on", "onto", "atop", "above", "over", "upon"})
#: Relation words after which the named cube is the top ("blue under red").
UNDER_WORDS: Final = frozenset({"under", "beneath", "below", "underneath"})
#: Colour words that name no cube here, to refuse them by name.
OTHER_COLOURS: Final = frozenset(
    {
        "yellow", "orange", "purple", "violet", "pink", "black", "white", "grey", "gray",
        "brown", "cyan", "magenta", "teal", "gold", "silver",
    }
)  # fmt: skip


class InstructionError(ValueError):
    """An instruction the rules cannot act on; the message lists what they can do."""

    def __init__(self, reason: str) -> None:
        examples = "; ".join(f"'{e}'" for e in EXAMPLES)
        super().__init__(
            f"{reason}. I can: put one cube (red, green or blue) in the bin or on its zone, "
            f"stack one cube on another, or sort the cubes into their zones, e.g. {examples}"
        )
        self.reason = reason


def tokenize(text: str) -> list[str]:
    """Lower-case words, punctuation dropped, "on top of" folded into "onto"."""
    t = re.sub(r"[^a-z\s]", " ", text.lower())
    t = re.sub(r"\bon\s+top\s+of\b|\bon\s+to\b|\bon\s+top\b", " onto ", t)
    t = re.sub(r"\bin\s+to\b", " into ", t)
    return t.split()


def parse_instruction(text: str) -> TaskSpec:
    """The task `text` asks for, or `InstructionError` naming why not (with examples)."""
    words = tokenize(text)
    if not words and text.strip():
        raise InstructionError(
            f"I did not understand {_echo(text)}: instructions are in English, with the cube "
            "colours red, green and blue"
        )
    if not words:
        raise InstructionError("the instruction is empty")
    others = sorted({w for w in words if w in OTHER_COLOURS})
    if others:
        raise InstructionError(
            f"there is no {' or '.join(others)} cube here (the cubes are {', '.join(CUBE_COLORS)})"
        )
    colours = [(i, w) for i, w in enumerate(words) if w in CUBE_COLORS]
    ws = set(words)

    if ws & SORT_WORDS or (ws & ALL_WORDS and ws & (ZONE_WORDS | COLOUR_WORDS)):
        named = {c for _, c in colours}
        if named and not ws & ALL_WORDS:
            raise InstructionError(
                f"sorting moves every cube; I cannot sort only the {', '.join(sorted(named))} one"
            )
        return TaskSpec("sort")

    if ws & ZONE_WORDS and colours and not ws & STACK_WORDS:
        distinct = sorted({c for _, c in colours}, key=CUBE_COLORS.index)
        if len(distinct) > 1:
            raise InstructionError(
                "each cube has a zone of its own colour: name one cube, not "
                + " and ".join(distinct)
            )
        return TaskSpec("zone", (distinct[0],))

    rel = [(i, w) for i, w in enumerate(words) if w in ON_WORDS | UNDER_WORDS]
    if ws & STACK_WORDS or (rel and len(colours) >= 2 and not ws & BIN_WORDS):
        return _stack(colours, rel)

    if ws & BIN_WORDS:
        distinct = sorted({c for _, c in colours}, key=CUBE_COLORS.index)
        if not distinct:
            raise InstructionError(
                "which cube should go in the bin? name its colour (red, green or blue)"
            )
        if len(distinct) > 1:
            raise InstructionError(
                f"I put one cube in the bin at a time, not {' and '.join(distinct)}"
            )
        return TaskSpec("pick_place", (distinct[0],))

    raise InstructionError(f"I did not understand {_echo(text)} (instructions are in English)")


def _echo(text: str, max_chars: int = ECHO_MAX_CHARS) -> str:
    """`text` quoted for a message, shortened to `max_chars` (the UI escapes it for markdown)."""
    t = " ".join(text.split())
    return repr(t if len(t) <= max_chars else t[: max_chars - 1] + "…")


def _stack(colours: list[tuple[int, str]], rel: list[tuple[int, str]]) -> TaskSpec:
    """`stack(top, bottom)` from colour positions and a relation word ("on", "under")."""
    if len(colours) < 2:
        raise InstructionError(
            "stacking needs two cubes: name the top and the bottom one, e.g. 'red on blue'"
        )
    if rel:
        i_rel, word = rel[0]
        after = [c for i, c in colours if i > i_rel]
        before = [c for i, c in colours if i < i_rel]
        if not after:
            raise InstructionError(f"which cube is the {word!r} one? name it after {word!r}")
        named = after[0]
        rest = before + after[1:]
        if not rest:
            raise InstructionError("stacking needs two cubes: name the top and the bottom one")
        other = rest[0]
        top, bottom = (other, named) if word in ON_WORDS else (named, other)
    else:
        top, bottom = colours[0][1], colours[1][1]
    if len({c for _, c in colours}) > 2:
        raise InstructionError("I stack two cubes at a time; name only two colours")
    if top == bottom:
        raise InstructionError(f"I cannot stack the {top} cube on itself; name two colours")
    return TaskSpec("stack", (top, bottom))


__all__ = ["EXAMPLES", "InstructionError", "parse_instruction", "tokenize"]
