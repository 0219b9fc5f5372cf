"""Free text -> task spec: a table of phrasings it must understand, and ones it must refuse."""

from __future__ import annotations

import pytest

from policy.expert.instructions import InstructionError, parse_instruction
from scenes.tasks import TASKS, TaskSpec

UNDERSTOOD = [
    ("Put the RED block into the basket!", "pick_place(red)"),
    ("put the red cube in the bin", "pick_place(red)"),
    ("drop green cube in box", "pick_place(green)"),
    ("Move the blue block to the container.", "pick_place(blue)"),
    ("pick up the green cube and place it in the bin", "pick_place(green)"),
    ("into the bin, the blue one", "pick_place(blue)"),
    ("place green cube on top of the blue one", "stack(green,blue)"),
    ("stack the red cube on the blue cube", "stack(red,blue)"),
    ("Stack red on green", "stack(red,green)"),
    ("put the blue block onto the red block", "stack(blue,red)"),
    ("on the green cube, put the red one", "stack(red,green)"),
    ("put the blue cube under the red cube", "stack(red,blue)"),
    ("stack blue and green", "stack(blue,green)"),
    ("sort the cubes by colour", "sort"),
    ("Sort the blocks by color.", "sort"),
    ("put each cube in the zone of its colour", "sort"),
    ("place every block on the matching coloured zone", "sort"),
    ("put the red cube on its zone", "zone(red)"),
    ("Move the GREEN block onto the green square.", "zone(green)"),
    ("blue cube to its area", "zone(blue)"),
]

REFUSED = [
    ("", "empty"),
    ("   ?!  ", "did not understand"),
    ("dance", "did not understand"),
    ("put the purple cube in the bin", "no purple cube"),
    ("stack red on red", "on itself"),
    ("put the cube in the bin", "which cube"),
    ("put the red and the blue cube in the bin", "one cube in the bin at a time"),
    ("stack the red cube", "two cubes"),
    ("put the red cube on the green zone", "zone of its own colour"),
    ("sort only the red cube", "sort only"),
]


@pytest.mark.parametrize(("text", "expected"), UNDERSTOOD)
def test_understood(text: str, expected: str) -> None:
    assert str(parse_instruction(text)) == expected


@pytest.mark.parametrize(("text", "why"), REFUSED)
def test_refused_with_reason_and_examples(text: str, why: str) -> None:
    with pytest.raises(InstructionError) as err:
        parse_instruction(text)
    msg = str(err.value)
    assert why in msg
    assert "put the red cube in the bin" in msg  # it lists what it can do


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_default_instruction_round_trips(name: str) -> None:
    """Each phrasing a task offers parses back to that task."""
    args = {"pick_place": ("green",), "zone": ("blue",), "stack": ("green", "red"), "sort": ()}[
        name
    ]
    task = TASKS[name](*args)
    for text in task.instructions():
        assert parse_instruction(text) == task.spec, text


def test_spec_string_round_trip() -> None:
    spec = TaskSpec("stack", ("red", "blue"))
    assert TaskSpec.parse(str(spec)) == spec
    assert TaskSpec.parse(" stack( red , blue ) ") == spec


@pytest.mark.parametrize("text", ["把红色方块放进箱子", "¿Pon el cubo rojo?", "1234 !!"])
def test_text_with_no_english_words_is_not_understood_not_empty(text: str) -> None:
    with pytest.raises(InstructionError) as e:
        parse_instruction(text)
    msg = str(e.value)
    assert "did not understand" in msg and "in English" in msg and "empty" not in msg
    assert text.strip()[:10] in msg  # echoed back (the UI escapes it)
    assert "put the red cube in the bin" in msg  # and the examples


def test_empty_text_is_still_called_empty() -> None:
    with pytest.raises(InstructionError, match="the instruction is empty"):
        parse_instruction("   ")


def test_a_long_unknown_instruction_is_echoed_shortened() -> None:
    with pytest.raises(InstructionError) as e:
        parse_instruction("dance " * 50)
    assert "did not understand 'dance dance" in str(e.value) and "…" in str(e.value)
