"""exercises.check / explain: one line of feedback, ✓ or ✗, never an exception; the right answer is
computed here from the cell's inputs, each exercise's solver against a hand-computed value; an open
answer is "saved", never ✓."""

import numpy as np
import pytest
import torch

from voxformer_edu import exercises, kitti
from voxformer_edu.attention import DeformableCrossAttention


def lines(capsys):
    return capsys.readouterr().out.strip().splitlines()


def line(capsys):
    out = lines(capsys)
    assert len(out) == 1, out
    return out[0]


@pytest.mark.parametrize("answer, expected", [
    (0.8, 4 / 5), (3, 3), ([1.0, 2.0], np.array([1.0, 2.0])), (torch.tensor([1.0, 2.0]), np.array([1.0, 2.0])),
    (np.ones((2, 3), bool), np.ones((2, 3), bool)), (True, True), (np.uint8(1), 1),
])
def test_verdict_right(answer, expected):
    assert exercises._verdict(answer, expected, 1e-6, 1e-9) == (True, "right.")


@pytest.mark.parametrize("answer, expected, says", [
    (None, 1.0, "not answered yet"), (..., 1.0, "not answered yet"), (0.7, 0.8, "not quite"),
    ([1.0, 2.0], np.array([1.0, 2.0, 3.0]), "expected shape"), ("0.8", 0.8, "expected a number"),
    (object(), 0.8, "expected a number"), (1, True, "not quite"), ({"a": 1}, np.zeros(3), "expected"),
])
def test_verdict_wrong_never_raises(answer, expected, says):
    ok, text = exercises._verdict(answer, expected, 1e-6, 1e-9)
    assert not ok and says in text


def test_check_prints_one_line_and_the_hint(capsys):
    dca = DeformableCrossAttention(d=16, heads=8, points=8)
    assert exercises.check("4.2", [128, 64], module=dca) is None
    assert line(capsys) == "✓ Exercise 4.2: right."
    exercises.check("4.2", [64, 64], module=dca)
    wrong = line(capsys)
    assert wrong.startswith("✗ Exercise 4.2: not quite") and exercises._EXERCISES["4.2"].hint in wrong
    exercises.check("4.2", None, module=dca)
    assert line(capsys).startswith("✗ Exercise 4.2: not answered yet")


def test_check_tolerance_is_the_exercises(capsys):
    fb = 388.1823
    exact = 40.0**2 / fb * 0.25 * (1 / (1 - 0.25 * 40 / fb))  # Z' - Z with Z' = fb / (fb / Z - e)
    exercises.check("1.1", 40.0**2 / fb * 0.25, fb=fb, at=40.0, disparity_error=0.25)  # the rule: 2.5 % off
    assert line(capsys).startswith("✓")
    exercises.check("1.1", 0.9 * exact, fb=fb, at=40.0, disparity_error=0.25)
    assert line(capsys).startswith("✗")


def test_check_without_its_inputs_says_so_and_never_raises(capsys):
    exercises.check("3.1", np.arange(3))
    out = line(capsys)
    assert out.startswith("✗ Exercise 3.1: could not work out the right answer") and "run the cells above" in out


def test_unknown_names_are_a_mistake_of_the_notebook():
    with pytest.raises(ValueError, match="no checked exercise '9.9'"):
        exercises.check("9.9", 1)
    with pytest.raises(ValueError, match="no open question '1.2'"):
        exercises.explain("1.2", "text")


def _runs(values):
    return [{"ranges": {"51.2": {"miou": v}, "12.8": {"miou": v}}} for v in values]


def _solvers():
    """(exercise, inputs, the answer worked out by hand) for every checked exercise."""
    rng = np.random.default_rng(0)
    grid = rng.random(kitti.GRID_SHAPE) < 0.3
    packed = kitti.pack_bits(grid)
    toy_target = np.array([0, 0, 1, 1, 2, 2, 255, 0]).reshape(2, 2, 2)
    changed = np.array([0, 1, 1, 2, 2, 2, 1, 2]).reshape(2, 2, 2)
    P2 = kitti.sequence_00_calibration()["P2"]
    depth_map = np.zeros((370, 1220))
    depth_map[200, 600] = 12.5
    fu, fv, cu, cv = P2[0, 0], P2[1, 1], P2[0, 2], P2[1, 2]
    small = rng.random((8, 4, 6)) < 0.1  # (X, Y, Z), a few occupied voxels
    features = torch.randn(10, 4)
    mask_token = torch.randn(4)
    features[[1, 4, 7]] = mask_token
    fmap = torch.arange(4 * 6 * 2, dtype=torch.float64).reshape(4, 6, 2)  # (H, W, D): linear in u and v
    u, v = 0.4 * 6 - 0.5, 0.6 * 4 - 0.5  # inside: bilinear reads a linear map exactly
    logits = torch.randn(1, 2, 4, 4, 2)
    target = torch.tensor(rng.choice([0, 1, 255], size=(1, 4, 4, 2)))
    diff = logits[:, 1] - logits[:, 0]
    o, counted = ((target != 0) & (target != 255)).float(), target != 255
    bce = (-(2.0 * o * torch.nn.functional.logsigmoid(diff) + (1 - o) * torch.nn.functional.logsigmoid(-diff)))[counted]
    frequencies = np.arange(1, 21) * 1000.0
    probs = rng.dirichlet(np.ones(3), size=8)
    t = np.array([0, 1, 1, 2, 0, 255, 1, 0])
    keep = t != 255
    p, tt = probs[keep, 1], t[keep]
    scal = -np.log(p[tt == 1].sum() / p.sum()) - np.log(p[tt == 1].sum() / 3) - np.log((1 - p[tt != 1]).sum() / 4)
    confusion = np.array([[5, 1, 0], [2, 7, 1], [0, 3, 4]])
    prediction = np.array([0, 1, 1, 9, 9, 0]).reshape(1, 2, 3)
    truth = np.array([0, 255, 1, 255, 9, 0]).reshape(1, 2, 3)
    return [
        ("0.1", dict(packed=packed, voxel=(100, 128, 5)), int(grid[100, 128, 5])),
        ("0.2", dict(prediction=changed, target=toy_target), [4 / 6, 4 / 6]),
        ("1.1", dict(fb=388.0, at=40.0, disparity_error=0.25), 388.0 / (388.0 / 40 - 0.25) - 40.0),
        ("1.2", dict(depth_map=depth_map, pixel=(200, 600), P2=P2),
         np.array([(600 - cu) * 12.5 / fu, (200 - cv) * 12.5 / fv, 12.5])),
        ("2.1", dict(m_in=grid), grid.reshape(128, 2, 128, 2, 16, 2).any(axis=(1, 3, 5))),
        ("2.2", dict(logits=logits, target=target, pos_weight=2.0), float(bce.mean())),
        ("3.1", dict(m_out=small), np.flatnonzero(small)),
        ("3.3", dict(features=features, mask_token=mask_token), 3),
        ("4.1", dict(fmap=fmap, point=(0.4, 0.6)), torch.tensor([12 * v + 2 * u, 12 * v + 2 * u + 1])),
        ("4.2", dict(module=DeformableCrossAttention(d=8, heads=2, points=3)), [12, 6]),
        ("5.1", dict(m_out=grid[:128, :128, :16]),
         grid[:128, :128, :16].reshape(64, 2, 64, 2, 8, 2).any(axis=(1, 3, 5))),
        ("5.3", dict(grid=(256, 256, 32), d=128), 256 * 256 * 32 * 128),
        ("6.1", dict(frequencies=frequencies, c=1), 1 / np.log(2000.001)),
        ("6.2", dict(probs=probs, target=t, c=1), scal),
        ("7.1", dict(confusion=confusion, c=1), 7 / (7 + 3 + 4)),
        ("7.2", dict(prediction=prediction, target=truth), 2 / 4),
        ("8.1", dict(runs=_runs([0.10, 0.12, 0.13]), metric="miou", range_m="51.2"), [35 / 3, 1.5]),
        ("8.3", dict(runs=_runs([0.10, 0.12]), others=_runs([0.09, 0.11]), metric="miou", range_m="12.8"), False),
    ]


SOLVERS = _solvers()


def test_every_checked_exercise_has_a_hand_computed_case():
    assert [name for name, _, _ in SOLVERS] == exercises.checked_names()


@pytest.mark.parametrize("name, inputs, by_hand", SOLVERS, ids=[s[0] for s in SOLVERS])
def test_solver_against_a_hand_computed_value(capsys, name, inputs, by_hand):
    exercise = exercises._EXERCISES[name]
    assert exercises._verdict(exercise.solve(**inputs), by_hand, 1e-5, 1e-9)[0]  # the library rounds in float32
    exercises.check(name, by_hand, **inputs)
    assert line(capsys) == f"✓ Exercise {name}: right."


def test_query_table_size_allocates_nothing():
    before = torch.cuda.memory_allocated() if torch.cuda.is_available() else 0
    assert exercises._EXERCISES["5.3"].solve(grid=(512, 512, 64), d=256) == 512 * 512 * 64 * 256  # 17 G parameters
    assert (torch.cuda.memory_allocated() if torch.cuda.is_available() else 0) == before


@pytest.mark.parametrize("text, says", [
    ("", "not answered yet"), (None, "not answered yet"), ("   ", "not answered yet"),
    ("far points", "2 words so far"), ("one", "1 word so far"),
])
def test_explain_without_an_answer_prints_a_cross_and_the_hint(capsys, text, says):
    exercises.explain("1.3", text)
    out = line(capsys)
    assert out.startswith("✗ Exercise 1.3") and says in out and exercises._QUESTIONS["1.3"].hint in out


@pytest.mark.parametrize("text", ["never " * 15, "far points have a larger depth error, which grows with the square of "
                                                "the distance to the camera"])
def test_explain_saves_any_answer_and_shows_the_discussion_points_never_a_tick(capsys, text):
    exercises.explain("1.3", text)
    out = lines(capsys)
    assert out[0].startswith("✎ Exercise 1.3: saved (") and "not graded" in out[0]
    assert out[1:] == [f"  - {p}" for p in exercises.discussion_points("1.3")]
    assert not any("✓" in o for o in out)


def test_every_question_has_discussion_points():
    for name in exercises.question_names():
        points = exercises.discussion_points(name)
        assert 3 <= len(points) <= 5 and all(p.endswith(".") for p in points), name
