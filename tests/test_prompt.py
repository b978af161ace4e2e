import pytest

from arthoi.errors import PromptError
from arthoi.priors.procedural.prompt import parse_prompt


@pytest.mark.parametrize("text,expected", [
    ("Open the fridge, find what you need.", ("fridge", "open")),
    ("Close the laptop screen gently.", ("laptop", "close")),
    ("Pull open the top drawer of the dresser", ("drawer", "open")),
    ("Shut the washing machine door", ("washing_machine", "close")),
    ("open the microwave oven", ("microwave", "open")),
    ("Please close the cupboard", ("cabinet", "close")),
    ("Push the box across the floor", ("box", "push")),
    ("Drag the crate towards you", ("box", "pull")),
])
def test_parse(text, expected):
    assert parse_prompt(text) == expected


def test_category_override():
    assert parse_prompt("Open it slowly.", category="microwave") == ("microwave", "open")


def test_unknown_object_lists_supported():
    with pytest.raises(PromptError, match="supported: cabinet, drawer, fridge"):
        parse_prompt("Open the piano")


def test_unknown_action_lists_supported():
    with pytest.raises(PromptError, match="supported: open, close"):
        parse_prompt("Kick the fridge")
    with pytest.raises(PromptError, match="supported: push, pull"):
        parse_prompt("Open the box")
