"""Automatic feedback for the notebooks' exercises: one line that says right or not, never an
error, and never the answer.

A checked exercise ends with one call of `check`: the cell passes the student's answer and the
data the exercise is about (its *inputs*), and this module computes the right value from those
inputs with the library. So no expression of a student's cell evaluates to the answer
(`tests/test_student.py` substitutes every one of them into the check and requires ✗):

    point = None  # np.array([x, y, z]), metres, camera 2's frame
    exercises.check("1.2", point, depth=stereo, pixel=(v, u), P2=P2)

It prints one line that starts with "✓ Exercise N.k" when the answer is right, or
"✗ Exercise N.k" and a hint when it is not (or not given yet), and returns None; it never
raises on a wrong answer, so a student's notebook always runs to the end. Each exercise's
hint and tolerance live here, beside the function that solves it (`_EXERCISES`).

An open question ("explain what you see") ends with `explain`: nobody can grade an explanation
automatically, so it never says ✓. Once a few sentences are written it says "saved" and shows
the discussion points of the teacher's guide (`docs/teaching.md` holds the same points and a
model answer for each question; a test keeps the two equal).

The master notebooks hold the solutions between the markers `### BEGIN SOLUTION` and
`### END SOLUTION`; `scripts/make_student.py` replaces them with a stub (`make student`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from voxformer_edu import depth, drawing, geometry, kitti, losses, metrics, queries
from voxformer_edu.attention import deformable_attention_core

__all__ = ["RIGHT", "WRONG", "SAVED", "MIN_WORDS", "check", "explain", "checked_names", "question_names",
           "discussion_points"]

RIGHT = "✓"  # the first character of the line of a right answer
WRONG = "✗"  # ... of a wrong or missing one
SAVED = "✎"  # ... of a written answer to an open question (never graded)
MIN_WORDS = 10  # the fewest words of an open answer before its discussion points are shown


@dataclass(frozen=True)
class _Exercise:
    """A checked exercise: how to compute its answer from the cell's inputs, and how to judge one."""
    solve: Callable[..., Any]  # inputs (keyword arguments of `check`) -> the right answer
    hint: str  # one sentence that helps without giving the answer away
    rtol: float = 1e-6  # tolerance of a numerical comparison, as in numpy.allclose
    atol: float = 1e-9


@dataclass(frozen=True)
class _Question:
    """An open question: a hint for an empty answer and the discussion points of the teacher's guide."""
    hint: str
    points: tuple[str, ...]


# ----------------------------------------------------------------------------------------
# What each checked exercise's answer is, computed from the inputs its cell passes


def _invalid_bit(packed, voxel) -> int:
    """0.1: the bit of `voxel` (i, j, l) in a voxel file's raw bytes `packed` (uint8 (262144,))."""
    return int(kitti.unpack_bits(np.asarray(packed, dtype=np.uint8))[tuple(voxel)])


def _precision_iou(prediction, target) -> list[float]:
    """0.2: [completion precision, completion IoU] of `prediction` against `target` (train ids)."""
    m = metrics.SSCMetrics()
    m.add_batch(np.asarray(prediction), np.asarray(target))
    scores = m.compute()
    return [scores["precision"], scores["iou"]]


def _depth_error(fb, at=40.0, disparity_error=0.25) -> float:
    """1.1: how much deeper a point at `at` metres lands when its disparity is `disparity_error` px short."""
    d = np.array([[fb / at, fb / at - disparity_error]])  # (1, 2) disparities in pixels
    z = depth.disparity_to_depth(d, fb)  # (1, 2) metres
    return float(z[0, 1] - z[0, 0])


def _backprojected_point(depth_map, pixel, P2) -> np.ndarray:
    """1.2: Eq. 1 for the pixel (v, u) of `depth_map` (H, W), metres: (3,) in camera 2's frame."""
    v, u = (int(p) for p in pixel)
    one = np.zeros(np.shape(depth_map), dtype=np.float64)
    one[v, u] = np.asarray(depth_map, dtype=np.float64)[v, u]
    points, _ = geometry.backproject_depth(one, P2)  # (1, 3)
    return points[0]


def _occupancy_1_2(m_in) -> np.ndarray:
    """2.1: the 1:2 occupancy (128, 128, 16) of a bool (256, 256, 32) grid."""
    return geometry.downsample_occupancy(torch.as_tensor(np.asarray(m_in))[None])[0].numpy()


def _stage1_bce(logits, target, pos_weight) -> float:
    """2.2: stage 1's loss of `logits` (B, 2, X, Y, Z) against `target` (B, X, Y, Z)."""
    return float(losses.occupancy_bce_loss(logits, target, pos_weight=pos_weight))


def _proposal_index(m_out) -> np.ndarray:
    """3.1: the flat x-major indices (Np,) of the occupied voxels of one bool grid `m_out` (h, w, z)."""
    occ = queries.propose(torch.as_tensor(np.asarray(m_out))[None])
    return occ.index[0, occ.mask[0]].numpy()


def _mask_token_count(features, mask_token) -> int:
    """3.3: how many rows of `features` (Nq, d) are the mask token (d,)."""
    return int((torch.as_tensor(features) == torch.as_tensor(mask_token)).all(-1).sum())


def _bilinear_sample(fmap, point) -> torch.Tensor:
    """4.1: a value map `fmap` (H, W, D) read at the normalised point (x, y), by the library's core op."""
    fmap = torch.as_tensor(fmap)
    H, W, D = fmap.shape
    value = fmap.reshape(1, H * W, 1, D)  # (N=1, S=H·W, M=1, D), pixels row-major
    location = torch.tensor(point, dtype=fmap.dtype).view(1, 1, 1, 1, 1, 2)  # (N, Lq, M, L, P, 2)
    weight = torch.ones(1, 1, 1, 1, 1, dtype=fmap.dtype)  # (N, Lq, M, L, P)
    return deformable_attention_core(value, torch.tensor([[H, W]]), location, weight)[0, 0]  # (D,)


def _layer_sizes(module) -> list[int]:
    """4.2: [outputs of the offset layer, outputs of the weight layer] of a deformable attention module."""
    return [module.sampling_offsets.out_features, module.attention_weights.out_features]


def _pooled_mask(m_out) -> np.ndarray:
    """5.1: the proposal mask (64, 64, 8) of the tiny query grid from one bool grid (128, 128, 16)."""
    return geometry.downsample_occupancy(torch.as_tensor(np.asarray(m_out))[None])[0].numpy()


def _query_table_size(grid, d) -> int:
    """5.3: the parameters of the query table Q on `grid` (h, w, z) at width `d` (built on the meta
    device: counted, never allocated)."""
    with torch.device("meta"):
        table = queries.VoxelQueries(grid=tuple(int(n) for n in grid), d=int(d)).table
    return table.numel()


def _class_weight(frequencies, c) -> float:
    """6.1: Eq. 6's weight of class `c` from the class frequencies (20,)."""
    return float(losses.class_weights(frequencies)[c])


def _scal_term(probs, target, c) -> float:
    """6.2: class `c`'s term -log P - log R - log S of sem_scal, from softmax probabilities (N, C)
    and targets (N,), 255 dropped."""
    probs, target = np.asarray(probs, dtype=np.float64), np.asarray(target)
    p, t = probs[target != kitti.IGNORE, c], target[target != kitti.IGNORE]
    precision = p[t == c].sum() / p.sum()
    recall = p[t == c].sum() / (t == c).sum()
    specificity = (1 - p[t != c]).sum() / (t != c).sum()
    return float(-np.log(precision) - np.log(recall) - np.log(specificity))


def _class_iou(confusion, c) -> float:
    """7.1: class `c`'s IoU from a confusion matrix (rows: prediction, columns: truth)."""
    confusion = np.asarray(confusion, dtype=np.float64)
    tp = confusion[c, c]
    return float(tp / (confusion[c, :].sum() + confusion[:, c].sum() - tp))


def _unscored_share(prediction, target) -> float:
    """7.2: the share of a prediction's occupied voxels whose target is 255 (never scored)."""
    prediction = np.asarray(prediction)
    scored = drawing.observed_only(prediction, target)
    return float(1 - (scored != 0).sum() / (prediction != 0).sum())


def _seed_values(runs, metric, range_m) -> np.ndarray:
    """One value per seed, in %, of `metric` at `range_m` from runs of results/ablations.json."""
    return np.array([100 * run["ranges"][range_m][metric] for run in runs])


def _mean_and_half_spread(runs, metric="miou", range_m="51.2") -> list[float]:
    """8.1: [mean over the seeds, half the spread (highest - lowest) / 2], in %."""
    v = _seed_values(runs, metric, range_m)
    return [float(v.mean()), float((v.max() - v.min()) / 2)]


def _every_seed_above(runs, others, metric="miou", range_m="51.2") -> bool:
    """8.3: is every seed of `runs` above every seed of `others`?"""
    return bool(_seed_values(runs, metric, range_m).min() > _seed_values(others, metric, range_m).max())


_EXERCISES: dict[str, _Exercise] = {
    "0.1": _Exercise(_invalid_bit, "compute k first, then shift byte k // 8 right by 7 - k % 8 and keep the lowest "
                                   "bit with & 1"),
    "0.2": _Exercise(_precision_iou, "voxel 7 is empty in the target: one more false positive in the "
                                     "predicted-occupied count and in the union, nothing new in the intersection"),
    "1.1": _Exercise(_depth_error, "the error grows like Z² / (fB) per pixel of disparity; multiply by the 0.25 px",
                     rtol=0.05),
    "1.2": _Exercise(_backprojected_point, "x uses the column u with c_u and f_u, y the row v with c_v and f_v, and z "
                                           "is the depth itself", rtol=1e-5),
    "2.1": _Exercise(_occupancy_1_2, "reshape(128, 2, 128, 2, 16, 2): axes 1, 3 and 5 run over the two voxels of a "
                                     "block"),
    "2.2": _Exercise(_stage1_bce, "build the per-voxel loss on the whole grid, then keep the counted voxels with "
                                  "[counted] and take the mean", rtol=1e-4),
    "3.1": _Exercise(_proposal_index, "flatten the grid in memory order (reshape(-1)) and take the positions that "
                                      "are True"),
    "3.3": _Exercise(_mask_token_count, "every voxel that is not proposed gets the mask token; frame 5 is the second "
                                        "sample of the batch"),
    "4.1": _Exercise(_bilinear_sample, "u = x·W - 0.5 and v = y·H - 0.5; fmap is indexed [row, column], i.e. [v, u]"),
    "4.2": _Exercise(_layer_sizes, "every head and point needs an offset (x, y) and one weight"),
    "5.1": _Exercise(_pooled_mask, "split each axis into (blocks, 2) with one reshape, then 'any' over the three "
                                   "axes of size 2"),
    "5.3": _Exercise(_query_table_size, "one row of d numbers for every voxel of the grid"),
    "6.1": _Exercise(_class_weight, "w_c = 1 / ln(f_c + 0.001), with the natural logarithm np.log", rtol=1e-5),
    "6.2": _Exercise(_scal_term, "P sums p over the car voxels and divides by all of p[:, 1]; S looks at the "
                                 "voxels that are not car"),
    "7.1": _Exercise(_class_iou, "FP: the rest of row 1 (predicted car); FN: the rest of column 1 (truly car)"),
    "7.2": _Exercise(_unscored_share, "count the voxels that are occupied in the prediction and 255 in the target, "
                                      "over all predicted occupied voxels"),
    "8.1": _Exercise(_mean_and_half_spread, 'each run has run["ranges"]["51.2"]["miou"], a fraction: multiply by '
                                            "100"),
    "8.3": _Exercise(_every_seed_above, "compare the lowest seed of VoxFormer-S with the highest seed of LMSCNet*"),
}

_QUESTIONS: dict[str, _Question] = {
    "0.3": _Question(
        "Think of where a laser ray stops, and of what the benchmark does with a voxel labelled 255.",
        ("A laser ray stops at the first surface it meets: the inside of buildings and cars, the space behind walls "
         "and everything beyond the sensor's range is never seen.",
         "The ground truth is built from the LiDAR sweeps along the drive, so a voxel that no sweep saw is invalid "
         "even where the scene has a class there.",
         "The benchmark labels those voxels 255 and never scores them: a prediction there is neither right nor "
         "wrong.",
         "So figures draw the ground truth without them, and a prediction in full colour only where it is scored.")),
    "1.3": _Question(
        "Which voxels can a depth map never fill, and what happens to a far point whose depth is off?",
        ("A depth map holds only the surfaces the camera sees: the backs of cars, the insides of buildings, the "
         "ground behind objects and all that lies outside the image stay empty in M_in, so recall is low at every "
         "range.",
         "Stereo's depth error grows with the square of the distance (Z² / (fB) per pixel of disparity): far points "
         "land metres away from their surface.",
         "Those points fall in voxels that are empty in the truth: more false alarms far away, so precision falls "
         "from 12.8 m to 51.2 m.")),
    "2.3": _Question(
        "Look at the gaps of M_in (behind objects, the far range) and at its stray voxels, then at the table.",
        ("Θ_occ fills what depth cannot see (the ground under and behind objects, the hidden sides of cars and "
         "walls, whole rows of road): recall gains most.",
         "It also drops stray far points that stereo errors scatter into empty space, so precision rises too.",
         "It only sees M_in, but it learned from many scenes what street geometry looks like (flat road, solid "
         "buildings, box-shaped cars) and completes the partial surfaces with that prior.")),
    "3.2": _Question(
        "Look at the proposals drawn as never observed, and recall which voxels stage 1's loss and the benchmark "
        "skip.",
        ("They sit high up, inside buildings and behind walls and cars: space the LiDAR never observed (255).",
         "Stage 1's loss ignores voxels labelled 255, so the network is free to call them occupied, and solid-looking "
         "space next to a wall usually is.",
         "They cost no score, since the benchmark never scores those voxels, but each one is a query that runs "
         "through the cross-attention: memory and time.")),
    "4.3": _Question(
        "Look at where the dots are and how big they are before and after.",
        ("Before training the points sit on the initial ring with equal weights 1 / P, up to about 128 image pixels "
         "from the reference point.",
         "The objective asks every head to read the feature at the reference point, so the offsets move the samples "
         "towards the car and the weight goes to the samples nearest to it.",
         "A trained VoxFormer has no such target: its offsets and weights learn to read whatever image features help "
         "to classify the voxel, e.g. an object's edges or its surroundings.")),
    "5.2": _Question(
        "Think of the camera's field of view, of what stage 1 completes, and of Eq. 5.",
        ("They lie outside camera 2's field of view: at the sides of the volume close to the car, beyond the image's "
         "left and right edges.",
         "Stage 1 completes the whole scene from M_in, so it also proposes occupied voxels that the image does not "
         "show, like the road beside the car.",
         "Their queries keep their learned table rows through the residual, and the 3D self-attention (Eq. 5) mixes "
         "in the features of neighbouring voxels that did see the image.")),
    "6.3": _Question(
        "Count the voxels per class, and compare how much one class can weigh in each loss.",
        ("With CE alone every voxel counts once (times its class weight): the thousands of empty, road and building "
         "voxels dominate, and the car's 12, the pole's 2 and the sign's single voxel barely move the loss.",
         "The scal losses add one precision, recall and specificity term per class present, whatever its size: a "
         "missed pole costs as much as a missed road.",
         "So the gradient reaches the rare classes, and they are found within the same number of steps.")),
    "7.3": _Question(
        "Compare the size of a pole with one 0.4 m query voxel, and the classes' share of the data.",
        ("Most person, pole, sign and trunk voxels are predicted empty, and many of the rest as the class around "
         "them (sidewalk, building).",
         "A pole is thinner than one 0.4 m query, so its feature is mostly the empty space or sidewalk around it, and "
         "these classes are a tiny share of the training voxels.",
         "What should help, and its cost: an image backbone with finer cells and more width (several times the compute per step); "
         "an output at the benchmark's 0.2 m grid or more training frames with small objects (memory, training "
         "time).")),
    "8.2": _Question(
        "Think of how much of the 51.2 m x 51.2 m x 6.4 m volume is empty, and what a query reads.",
        ("Most random queries land in empty air or in space no camera sees: their cross-attention reads nothing in "
         "particular, and the voxels that are really occupied are left to the mask token.",
         "Occupancy queries sit on the surfaces that depth found, where the image has something to say.",
         "Dense queries cover every occupied voxel too, but every voxel runs the cross-attention: memory and time "
         "grow, and most of the work goes to empty voxels.",
         "Every voxel along a camera ray reads the same pixel, so the empty air in front of a surface looks like the "
         "surface and gets filled.")),
}


def checked_names() -> list[str]:
    """The numbers ("1.2") of the exercises `check` knows, in order."""
    return list(_EXERCISES)


def question_names() -> list[str]:
    """The numbers ("1.3") of the open questions `explain` knows, in order."""
    return list(_QUESTIONS)


def discussion_points(name: str) -> tuple[str, ...]:
    """The discussion points of open question `name`, as `explain` shows them (and the teacher's guide lists them)."""
    if name not in _QUESTIONS:
        raise ValueError(f"no open question {name!r}; the questions are {', '.join(_QUESTIONS)}")
    return _QUESTIONS[name].points


# ----------------------------------------------------------------------------------------
# Feedback


def _say(name: str, mark: str, text: str) -> None:
    print(f"{mark} Exercise {name}: {text}")


def _as_array(value):
    """`value` as a numpy array (torch tensors included), or None when it cannot be one."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - anything a student may type
        return None


def _verdict(answer, expected, rtol: float, atol: float) -> tuple[bool, str]:
    """(right, what to say) for an answer against the expected value. Never raises."""
    if answer is None or answer is Ellipsis:
        return False, "not answered yet."
    try:
        if isinstance(expected, (bool, np.bool_)):
            ok = isinstance(answer, (bool, np.bool_)) and bool(answer) == bool(expected)
            return ok, "right." if ok else f"not quite ({answer!r})."
        a, e = _as_array(answer), _as_array(expected)
        if a is None or a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            return False, f"expected a number or an array of numbers, got {type(answer).__name__}."
        if a.shape != e.shape:
            return False, f"expected shape {e.shape}, got {a.shape}."
        ok = bool(np.allclose(a.astype(np.float64), e.astype(np.float64), rtol=rtol, atol=atol, equal_nan=True))
    except Exception as err:  # noqa: BLE001 - feedback, never an error
        return False, f"could not compare the answer ({type(err).__name__}: {err})."
    if ok:
        return True, "right."
    shown = np.array2string(a, precision=4, threshold=8) if a.ndim else f"{float(a):.6g}"
    return False, f"not quite (you have {shown})."


def check(name: str, answer, **inputs) -> None:
    """Judge the answer to checked exercise `name` and print one line of feedback.

    Args:
        name: the exercise's number, e.g. "1.2" (notebook 01, exercise 2).
        answer: the student's value: a number, an array or tensor of any shape, a list of
            numbers or a bool; None means not answered yet.
        **inputs: the data the exercise is about, by the names its solver takes (e.g.
            `depth=stereo, pixel=(v, u), P2=P2` for 1.2); the right answer is computed
            from them here, never in the notebook.

    Returns:
        None (nothing for the notebook to display under the line). Never raises on a wrong answer.

    Raises:
        ValueError: `name` is no checked exercise (a mistake in the notebook, not in an answer).
    """
    if name not in _EXERCISES:
        raise ValueError(f"no checked exercise {name!r}; the exercises are {', '.join(_EXERCISES)}")
    exercise = _EXERCISES[name]
    try:
        expected = exercise.solve(**inputs)
    except Exception as err:  # noqa: BLE001 - feedback, never an error
        return _say(name, WRONG, f"could not work out the right answer from the cell's data ({type(err).__name__}: "
                                 f"{err}); run the cells above first. Hint: {exercise.hint}")
    ok, text = _verdict(answer, expected, exercise.rtol, exercise.atol)
    return _say(name, RIGHT if ok else WRONG, text if ok else f"{text} Hint: {exercise.hint}")


def explain(name: str, text) -> None:
    """Feedback on a written answer to open question `name`: "saved", never ✓.

    An empty answer, or one of fewer than `MIN_WORDS` words, prints a "✗" line with a hint.
    A longer one prints a "✎ ... saved" line and, below it, the discussion points of the
    teacher's guide to compare it with. Nothing judges what the answer says.

    Args:
        name: the question's number, e.g. "1.3".
        text: the student's answer (a string; "" or None means not answered yet).

    Returns:
        None. Never raises on an answer.

    Raises:
        ValueError: `name` is no open question (a mistake in the notebook).
    """
    if name not in _QUESTIONS:
        raise ValueError(f"no open question {name!r}; the questions are {', '.join(_QUESTIONS)}")
    question = _QUESTIONS[name]
    if not isinstance(text, str) or not text.strip():
        return _say(name, WRONG, f"not answered yet: write a few sentences in the string. Hint: {question.hint}")
    n = len(re.findall(r"\w+", text))
    if n < MIN_WORDS:
        return _say(name, WRONG, f"{n} word{'s' * (n != 1)} so far: write a few sentences ({MIN_WORDS} words or more) "
                                 f"to see the discussion points. Hint: {question.hint}")
    _say(name, SAVED, f"saved ({n} words, in this cell; an open question is not graded). Compare your answer with "
                      "the discussion points of the teacher's guide:")
    for point in question.points:
        print(f"  - {point}")
