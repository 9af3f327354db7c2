"""Automatic feedback for the notebooks' exercises: a line that says right or not, never an error.

Each exercise of a notebook ends with one call here. It prints one line that starts with
"✓ Exercise N.k" when the answer is right, or "✗ Exercise N.k" and a hint when it is not (or
not given yet), and returns None (so a notebook shows only that line); it never raises on a wrong answer, so a student's
notebook always runs to the end. The expected values are computed in the notebook from the
library, never typed in: the data decides them.

    answer = None  # the x coordinate of the point, in metres
    exercises.check("1.1", answer, expected=points[0, 0], hint="x = (u - c_u) z / f_u")

`check` compares numbers, arrays (shape and values, to a tolerance), booleans and strings;
`explain` takes a short written answer to an open question and checks only that it is there
and talks about the right things. The master notebooks hold the solutions between nbgrader's
markers; `scripts/make_student.py` replaces them with stubs (`make student`).
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["RIGHT", "WRONG", "check", "explain"]

RIGHT = "✓"  # the first character of the line of a right answer
WRONG = "✗"  # ... and of a wrong or missing one


def _say(name: str, ok: bool, text: str) -> None:
    print(f"{RIGHT if ok else WRONG} Exercise {name}: {text}")


def _as_array(value):
    """`value` as a numpy array (torch tensors included), or None when it cannot be one."""
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - anything a student may type
        return None


def check(name: str, answer, expected, hint: str, rtol: float = 1e-6, atol: float = 1e-9) -> None:
    """Compare an answer with the expected value and print one line of feedback.

    Args:
        name: the exercise's number, e.g. "1.2" (notebook 01, exercise 2).
        answer: the student's value: a number, an array or tensor of any shape, a bool or a
            string; None means not answered yet.
        expected: the right value, of the same kind (computed from the library).
        hint: one sentence that helps without giving the answer away.
        rtol, atol: tolerance of a numerical comparison, as in `numpy.allclose`; use a large
            `rtol` (e.g. 0.1) for an estimate.

    Returns:
        None (nothing for the notebook to display under the line). Never raises on a wrong answer.
    """
    if answer is None or answer is Ellipsis:
        return _say(name, False, f"not answered yet. Hint: {hint}")
    try:
        if isinstance(expected, str):
            ok = isinstance(answer, str) and answer.strip().lower() == expected.strip().lower()
            return _say(name, ok, "right." if ok else f"not quite ({answer!r}). Hint: {hint}")
        if isinstance(expected, (bool, np.bool_)):
            ok = isinstance(answer, (bool, np.bool_)) and bool(answer) == bool(expected)
            return _say(name, ok, "right." if ok else f"not quite ({answer!r}). Hint: {hint}")
        a, e = _as_array(answer), _as_array(expected)
        if a is None or a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            return _say(name, False, f"expected a number or an array of numbers, got {type(answer).__name__}. "
                                     f"Hint: {hint}")
        if a.shape != e.shape:
            return _say(name, False, f"expected shape {e.shape}, got {a.shape}. Hint: {hint}")
        ok = bool(np.allclose(a.astype(np.float64), e.astype(np.float64), rtol=rtol, atol=atol, equal_nan=True))
    except Exception as err:  # noqa: BLE001 - feedback, never an error
        return _say(name, False, f"could not compare the answer ({type(err).__name__}: {err}). Hint: {hint}")
    if ok:
        return _say(name, True, "right.")
    shown = np.array2string(a, precision=4, threshold=8) if a.ndim else f"{float(a):.6g}"
    return _say(name, False, f"not quite (you have {shown}). Hint: {hint}")


def explain(name: str, text, mentions=(), hint: str = "", min_words: int = 15) -> None:
    """Feedback on a written answer to an open question ("explain what you see").

    Nobody can grade an explanation automatically; this only checks that there is one of
    at least `min_words` words and that it names at least one of `mentions` (words a good
    answer can hardly avoid), then prints what to compare it with.

    Args:
        name: the exercise's number, e.g. "1.3".
        text: the student's answer (a string; "" or None means not answered yet).
        mentions: words or word stems, any one of which a good answer contains
            (case-insensitive), e.g. ("distance", "far").
        hint: what a good answer talks about, shown when the answer falls short.
        min_words: the fewest words that count as an answer.

    Returns:
        None. Never raises.
    """
    if not isinstance(text, str) or not text.strip():
        return _say(name, False, f"not answered yet: write a few sentences in the string. {hint}".rstrip())
    words = re.findall(r"\w+", text)
    if len(words) < min_words:
        return _say(name, False, f"{len(words)} words is too short (at least {min_words}). {hint}".rstrip())
    lower = text.lower()
    if mentions and not any(m.lower() in lower for m in mentions):
        return _say(name, False, f"your answer does not mention {' or '.join(repr(m) for m in mentions)}. "
                                 f"{hint}".rstrip())
    return _say(name, True, "answered; compare it with your neighbour's and with the discussion in the teacher's "
                            "guide.")
