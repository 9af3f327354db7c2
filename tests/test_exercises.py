"""exercises.check / explain: one line of feedback, ✓ or ✗, never an exception."""

import numpy as np
import pytest
import torch

from voxformer_edu import exercises


def lines(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, out
    return out[0]


@pytest.mark.parametrize("answer, expected", [
    (0.8, 4 / 5), (3, 3), ([1.0, 2.0], np.array([1.0, 2.0])), (torch.tensor([1.0, 2.0]), np.array([1.0, 2.0])),
    (np.ones((2, 3), bool), np.ones((2, 3), bool)), ("Car", "car"), (True, True), (np.uint8(1), 1),
])
def test_right_answer_prints_a_tick(capsys, answer, expected):
    exercises.check("1.2", answer, expected, hint="h")
    assert lines(capsys).startswith("✓ Exercise 1.2")


@pytest.mark.parametrize("answer, expected, says", [
    (None, 1.0, "not answered yet"), (..., 1.0, "not answered yet"), (0.7, 0.8, "not quite"),
    ([1.0, 2.0], np.array([1.0, 2.0, 3.0]), "expected shape"), ("truck", "car", "not quite"),
    ("0.8", 0.8, "expected a number"), (object(), 0.8, "expected a number"), (1, True, "not quite"),
    ({"a": 1}, np.zeros(3), "expected"),
])
def test_wrong_answer_prints_a_cross_and_the_hint_and_never_raises(capsys, answer, expected, says):
    assert exercises.check("0.1", answer, expected, hint="look at the bits") is None
    line = lines(capsys)
    assert line.startswith("✗ Exercise 0.1") and says in line and "look at the bits" in line


def test_tolerance(capsys):
    exercises.check("1.1", 1.04, 1.07, hint="", rtol=0.05)
    assert lines(capsys).startswith("✓")
    exercises.check("1.1", 1.04, 1.07, hint="")
    assert lines(capsys).startswith("✗")


@pytest.mark.parametrize("text, ok, says", [
    ("", False, "not answered yet"), (None, False, "not answered yet"), ("far points", False, "too short"),
    ("the answer is long enough to count as one but talks about nothing in particular at all today", False,
     "does not mention"),
    ("far points have a larger depth error, which grows with the square of the distance to the camera", True,
     "answered"),
])
def test_explain(capsys, text, ok, says):
    exercises.explain("2.3", text, mentions=("distance",), hint="Think.")
    line = lines(capsys)
    assert line.startswith(("✓" if ok else "✗") + " Exercise 2.3") and says in line
