"""Losses of §3.5: Eq. 6 weighted cross-entropy, MonoScene's sem_scal / geo_scal, stage-1 BCE."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from voxformer_edu.losses import (
    SEMANTIC_KITTI_FREQUENCIES,
    ce_ssc_loss,
    class_weights,
    frequencies_from_targets,
    geo_scal_loss,
    occupancy_bce_loss,
    sem_scal_loss,
)

torch.set_num_threads(1)


def logits_from_probs(probs):
    """(K, C) probabilities -> (1, C, K, 1, 1) logits whose softmax gives them back."""
    p = torch.tensor(probs, dtype=torch.float64)
    return p.log().T.reshape(1, p.shape[1], p.shape[0], 1, 1)


def as_target(ids):
    return torch.tensor(ids, dtype=torch.uint8).reshape(1, len(ids), 1, 1)


def random_case(seed, shape=(2, 4, 3, 2, 2), ignore_fraction=0.2, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    B, C, X, Y, Z = shape
    logits = torch.randn(shape, generator=g, dtype=dtype) * 2
    target = torch.randint(0, C, (B, X, Y, Z), generator=g)
    target[torch.rand((B, X, Y, Z), generator=g) < ignore_fraction] = 255
    return logits, target


# ----------------------------------------------------------------------------------------
# Naive float64 references, written from the definitions with loops over voxels


def naive_scal_terms(p, t):
    """-log precision, -log recall, -log specificity of soft prediction p of binary target t."""
    tp = sum(pi * ti for pi, ti in zip(p, t))
    sum_p, n_pos, n_neg = sum(p), sum(t), sum(1 - ti for ti in t)
    tn = sum((1 - pi) * (1 - ti) for pi, ti in zip(p, t))
    terms = []
    if sum_p > 0:
        terms.append(-math.log(tp / sum_p))
    if n_pos > 0:
        terms.append(-math.log(tp / n_pos))
    if n_neg > 0:
        terms.append(-math.log(tn / n_neg))
    return sum(terms)


def voxels(logits, target):
    """Lists of (probability vector, target id) over the non-ignored voxels of the batch."""
    probs = torch.softmax(logits.double(), dim=1).permute(0, 2, 3, 4, 1).reshape(-1, logits.shape[1])
    ids = target.reshape(-1).tolist()
    return [(probs[k].tolist(), ids[k]) for k in range(len(ids)) if ids[k] != 255]


def naive_sem_scal(logits, target):
    vox = voxels(logits, target)
    total, n_present = 0.0, 0
    for c in range(logits.shape[1]):
        t = [int(tk == c) for _, tk in vox]
        if sum(t) == 0:
            continue
        n_present += 1
        total += naive_scal_terms([pk[c] for pk, _ in vox], t)
    return total / n_present if n_present else 0.0


def naive_geo_scal(logits, target):
    vox = voxels(logits, target)
    p_occ = [1 - pk[0] for pk, _ in vox]
    occ = [int(tk != 0) for _, tk in vox]
    tp = sum(p * o for p, o in zip(p_occ, occ))
    total = 0.0
    if sum(occ) > 0:
        total += -math.log(tp / sum(p_occ)) - math.log(tp / sum(occ))
    if len(occ) - sum(occ) > 0:
        total += -math.log(sum((1 - p) * (1 - o) for p, o in zip(p_occ, occ)) / (len(occ) - sum(occ)))
    return total


def naive_ce(logits, target, weights):
    num = den = 0.0
    for pk, tk in voxels(logits, target):
        w = 1.0 if weights is None else float(weights[tk])
        num += -w * math.log(pk[tk])
        den += w
    return num / den


# ----------------------------------------------------------------------------------------
# ce_ssc_loss (Eq. 6)


def test_ce_hand_computed():
    # v0: p = (0.5, 0.5), t = 0 -> ln 2;  v1: p = (0.75, 0.25), t = 1 -> ln 4;  v2 ignored.
    logits = logits_from_probs([[0.5, 0.5], [0.75, 0.25], [0.25, 0.75]])
    target = as_target([0, 1, 255])
    w = torch.tensor([1.0, 3.0])
    expected = (1 * math.log(2) + 3 * math.log(4)) / (1 + 3)  # = 7 ln2 / 4
    assert ce_ssc_loss(logits, target, w).item() == pytest.approx(expected, rel=1e-12)
    assert ce_ssc_loss(logits, target, None).item() == pytest.approx((math.log(2) + math.log(4)) / 2, rel=1e-12)


@pytest.mark.parametrize("shape", [(1, 3, 2, 2, 2), (2, 4, 3, 2, 2), (3, 20, 4, 4, 2)])
def test_ce_is_torch_weighted_mean(shape):
    logits, target = random_case(1, shape)
    w = torch.rand(shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.1
    ours = ce_ssc_loss(logits, target, w)
    ref = F.cross_entropy(logits, target, weight=w, ignore_index=255, reduction="mean")
    torch.testing.assert_close(ours, ref)
    assert ours.item() == pytest.approx(naive_ce(logits, target, w.tolist()), rel=1e-10)


def test_ce_ignores_255_whatever_the_logits():
    logits, target = random_case(3)
    ignored = (target == 255)[:, None].expand_as(logits)
    changed = torch.where(ignored, torch.randn_like(logits) * 50, logits)
    w = class_weights(SEMANTIC_KITTI_FREQUENCIES[:4]).double()
    assert ce_ssc_loss(changed, target, w).item() == pytest.approx(ce_ssc_loss(logits, target, w).item(), rel=1e-12)


def test_ce_uint8_target_and_float32():
    logits, target = random_case(4, dtype=torch.float32)
    w = torch.tensor([0.5, 1.0, 2.0, 1.5])
    a = ce_ssc_loss(logits, target.to(torch.uint8), w)
    b = F.cross_entropy(logits, target, weight=w, ignore_index=255)
    torch.testing.assert_close(a, b)


def test_ce_bad_inputs():
    logits, target = random_case(5)
    with pytest.raises(ValueError, match="target has shape"):
        ce_ssc_loss(logits, target[:, :-1], None)
    with pytest.raises(ValueError, match="class_weights has shape"):
        ce_ssc_loss(logits, target, torch.ones(3))
    with pytest.raises(ValueError, match=r"\(B, C, X, Y, Z\)"):
        ce_ssc_loss(logits[0], target[0], None)
    with pytest.raises(TypeError, match="integer train ids"):
        ce_ssc_loss(logits, target.double(), None)


# ----------------------------------------------------------------------------------------
# sem_scal_loss


def test_sem_scal_hand_computed():
    # Two classes, p_1 = 0.2, 0.6, 0.9 (and a 4th voxel that is ignored), targets 0, 1, 1.
    logits = logits_from_probs([[0.8, 0.2], [0.4, 0.6], [0.1, 0.9], [0.5, 0.5]])
    target = as_target([0, 1, 1, 255])
    # class 0: tp = 0.8, Σp = 0.8 + 0.4 + 0.1 = 1.3, n = 1; specificity = (0.6 + 0.9) / 2
    class0 = -math.log(0.8 / 1.3) - math.log(0.8 / 1) - math.log(1.5 / 2)
    # class 1: tp = 0.6 + 0.9 = 1.5, Σp = 1.7, n = 2; specificity = (1 - 0.2) / 1
    class1 = -math.log(1.5 / 1.7) - math.log(1.5 / 2) - math.log(0.8 / 1)
    assert sem_scal_loss(logits, target).item() == pytest.approx((class0 + class1) / 2, rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shape", [(1, 3, 2, 2, 2), (2, 4, 3, 2, 2), (2, 6, 2, 3, 2)])
def test_sem_scal_matches_naive_loop(seed, shape):
    logits, target = random_case(seed, shape)
    target[target == shape[1] - 1] = 0  # the last class is absent: it must not count
    assert sem_scal_loss(logits, target).item() == pytest.approx(naive_sem_scal(logits, target), rel=1e-10)


def test_sem_scal_matches_monoscene_bce_form():
    # MonoScene writes each term as binary_cross_entropy(ratio, 1); written that way here.
    logits, target = random_case(7, (1, 3, 3, 3, 2))
    p = torch.softmax(logits, 1)[0].reshape(3, -1)
    t = target.reshape(-1)
    keep = t != 255
    p, t = p[:, keep], t[keep]
    total, count = 0.0, 0
    for c in range(3):
        pos = (t == c).double()
        if pos.sum() == 0:
            continue
        count += 1
        one = torch.ones((), dtype=torch.float64)
        total += F.binary_cross_entropy((p[c] * pos).sum() / p[c].sum(), one)
        total += F.binary_cross_entropy((p[c] * pos).sum() / pos.sum(), one)
        total += F.binary_cross_entropy(((1 - p[c]) * (1 - pos)).sum() / (1 - pos).sum(), one)
    assert sem_scal_loss(logits, target).item() == pytest.approx(float(total) / count, rel=1e-10)


def test_sem_scal_gradcheck():
    logits, target = random_case(8, (1, 3, 2, 2, 2))
    logits.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: sem_scal_loss(x, target), (logits,))


# ----------------------------------------------------------------------------------------
# geo_scal_loss


def test_geo_scal_hand_computed():
    # Three classes (0 empty): p_occ = 1 - p_0 = 0.3, 0.9, 0.6; occupied = 0, 1, 1; 4th voxel ignored.
    probs = [[0.7, 0.2, 0.1], [0.1, 0.3, 0.6], [0.4, 0.5, 0.1], [0.5, 0.25, 0.25]]
    logits = logits_from_probs(probs)
    target = as_target([0, 2, 1, 255])
    expected = -math.log(1.5 / 1.8) - math.log(1.5 / 2) - math.log(0.7 / 1)
    assert geo_scal_loss(logits, target).item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shape", [(1, 3, 2, 2, 2), (2, 5, 3, 2, 2)])
def test_geo_scal_matches_naive_loop(seed, shape):
    logits, target = random_case(seed, shape)
    assert geo_scal_loss(logits, target).item() == pytest.approx(naive_geo_scal(logits, target), rel=1e-10)


def test_geo_scal_gradcheck():
    logits, target = random_case(9, (1, 3, 2, 2, 2))
    logits.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: geo_scal_loss(x, target), (logits,))


# ----------------------------------------------------------------------------------------
# Degenerate targets: every voxel ignored, a single class


@pytest.mark.parametrize("loss_fn", [
    lambda x, t: ce_ssc_loss(x, t, torch.ones(x.shape[1], dtype=x.dtype)),
    sem_scal_loss,
    geo_scal_loss,
    lambda x, t: occupancy_bce_loss(x[:, :2], t),
])
def test_all_ignored_is_zero_with_finite_gradient(loss_fn):
    logits, target = random_case(10, (2, 3, 2, 2, 2), dtype=torch.float32)
    target[:] = 255
    logits.requires_grad_(True)
    loss = loss_fn(logits, target)
    loss.backward()
    assert loss.item() == 0.0
    assert torch.isfinite(logits.grad).all() and (logits.grad == 0).all()


@pytest.mark.parametrize("cls", [0, 2])
def test_single_class_target_is_finite_and_exact(cls):
    logits, target = random_case(11, (1, 3, 3, 2, 2), dtype=torch.float32)
    target[:] = cls
    target[0, 0, 0, 0] = 255
    logits.requires_grad_(True)
    p = torch.softmax(logits.detach().double(), 1)[:, :, target[0] != 255]  # (1, 3, K)
    # sem_scal: only class `cls` is present; precision is 1, specificity undefined.
    sem = sem_scal_loss(logits, target)
    assert sem.item() == pytest.approx(-math.log(p[0, cls].mean().item()), rel=1e-5)
    # geo_scal: all occupied -> precision 1 and recall; all empty -> specificity only.
    geo = geo_scal_loss(logits, target)
    p_right = p[0, 0].mean() if cls == 0 else (1 - p[0, 0]).mean()
    assert geo.item() == pytest.approx(-math.log(p_right.item()), rel=1e-5)
    (sem + geo + ce_ssc_loss(logits, target, None)).backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0


def test_confident_wrong_prediction_stays_finite():
    # p_c underflows to 0 for a present class: -log is capped instead of inf / NaN.
    logits = torch.zeros(1, 2, 2, 1, 1)
    logits[0, 0] = 200.0  # the softmax puts all mass on class 0 in float32
    target = torch.tensor([1, 1]).reshape(1, 2, 1, 1)
    logits.requires_grad_(True)
    loss = sem_scal_loss(logits, target) + geo_scal_loss(logits, target)
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 50
    assert torch.isfinite(logits.grad).all()


# ----------------------------------------------------------------------------------------
# occupancy_bce_loss (stage 1)


def test_occupancy_bce_hand_computed():
    # (l_empty, l_occ): p_occ = 0.5 (t 0), 0.75 (t 5: occupied), ignored, 0.75 (t 0).
    logits = torch.tensor([[0, 0], [0, math.log(3)], [math.log(3), 0], [0, math.log(3)]], dtype=torch.float64)
    logits = logits.T.reshape(1, 2, 4, 1, 1)
    target = as_target([0, 5, 255, 0])
    expected = (math.log(2) - math.log(0.75) - math.log(0.25)) / 3
    assert occupancy_bce_loss(logits, target).item() == pytest.approx(expected, rel=1e-12)
    expected_pw = (math.log(2) - 2 * math.log(0.75) - math.log(0.25)) / 3
    assert occupancy_bce_loss(logits, target, pos_weight=2.0).item() == pytest.approx(expected_pw, rel=1e-12)
    # a bool occupancy target gives the same as train ids without ignored voxels
    bool_target = as_target([0, 5, 0, 0]) != 0
    ids_target = as_target([0, 5, 0, 0])
    torch.testing.assert_close(occupancy_bce_loss(logits, bool_target), occupancy_bce_loss(logits, ids_target))


@pytest.mark.parametrize("shape", [(1, 2, 4, 4, 2), (3, 2, 8, 4, 2)])
def test_occupancy_bce_is_two_way_cross_entropy(shape):
    g = torch.Generator().manual_seed(12)
    logits = torch.randn(shape, generator=g, dtype=torch.float64)
    B, _, X, Y, Z = shape
    target = torch.randint(0, 20, (B, X, Y, Z), generator=g)
    target[torch.rand((B, X, Y, Z), generator=g) < 0.3] = 255
    binary = torch.where(target == 255, 255, (target != 0).long())
    torch.testing.assert_close(occupancy_bce_loss(logits, target), F.cross_entropy(logits, binary, ignore_index=255))
    # pos_weight is torch's BCEWithLogits pos_weight, averaged over the counted voxels
    keep = target != 255
    ref = F.binary_cross_entropy_with_logits(
        (logits[:, 1] - logits[:, 0])[keep],
        (target[keep] != 0).double(),
        pos_weight=torch.tensor(1.7, dtype=torch.float64),
    )
    torch.testing.assert_close(occupancy_bce_loss(logits, target, pos_weight=1.7), ref)


def test_occupancy_bce_bad_inputs():
    with pytest.raises(ValueError, match=r"\(B, 2, X, Y, Z\)"):
        occupancy_bce_loss(torch.zeros(1, 3, 2, 2, 2), torch.zeros(1, 2, 2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="target has shape"):
        occupancy_bce_loss(torch.zeros(1, 2, 2, 2, 2), torch.zeros(1, 2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="pos_weight"):
        occupancy_bce_loss(torch.zeros(1, 2, 2, 2, 2), torch.zeros(1, 2, 2, 2, dtype=torch.long), pos_weight=0.0)


# ----------------------------------------------------------------------------------------
# Every loss goes down when optimised


@pytest.mark.parametrize("name", ["ce", "sem_scal", "geo_scal", "occupancy"])
def test_short_optimisation_lowers_the_loss(name):
    g = torch.Generator().manual_seed(13)
    C = 2 if name == "occupancy" else 4
    target = torch.randint(0, C if name != "occupancy" else 20, (2, 4, 4, 2), generator=g)
    target[torch.rand(target.shape, generator=g) < 0.2] = 255
    logits = torch.nn.Parameter(torch.randn(2, C, 4, 4, 2, generator=g))
    w = torch.tensor([0.5, 1.0, 2.0, 1.0])
    fn = {
        "ce": lambda x: ce_ssc_loss(x, target, w),
        "sem_scal": lambda x: sem_scal_loss(x, target),
        "geo_scal": lambda x: geo_scal_loss(x, target),
        "occupancy": lambda x: occupancy_bce_loss(x, target, pos_weight=1.2),
    }[name]
    opt = torch.optim.Adam([logits], lr=0.1)
    first = fn(logits).item()
    for _ in range(40):
        opt.zero_grad()
        loss = fn(logits)
        loss.backward()
        opt.step()
    assert fn(logits).item() < 0.3 * first


# ----------------------------------------------------------------------------------------
# Class weights and frequencies


def test_class_weights_formula_on_raw_counts():
    w = class_weights(SEMANTIC_KITTI_FREQUENCIES)
    assert w.shape == (20,) and w.dtype == torch.float32
    assert w[0].item() == pytest.approx(1 / math.log(5.41773033e9 + 0.001), rel=1e-6)  # 0.04462
    assert w[0].item() == pytest.approx(0.04462, abs=1e-5)
    assert w[3].item() == pytest.approx(1 / math.log(1.18809e5 + 0.001), rel=1e-6)
    # rarer classes weigh more; empty weighs least
    assert int(w.argmin()) == 0 and int(w.argmax()) == 3
    # the VoxFormer release hard-codes these weights times 10, rounded to 3 decimals
    release = [0.446, 0.603, 0.852, 0.856, 0.747, 0.734, 0.801, 0.796, 0.818, 0.557,
               0.653, 0.568, 0.683, 0.560, 0.603, 0.530, 0.688, 0.574, 0.716, 0.786]
    np.testing.assert_allclose(np.round(10 * w.double().numpy(), 3), release, atol=1e-9)


def test_class_weights_scale_cancels_in_the_weighted_mean():
    logits, target = random_case(14, (1, 20, 4, 4, 2))
    w = class_weights(SEMANTIC_KITTI_FREQUENCIES).double()
    assert ce_ssc_loss(logits, target, 10 * w).item() == pytest.approx(ce_ssc_loss(logits, target, w).item(), rel=1e-12)


def test_class_weights_edge_cases():
    w = class_weights(np.array([1e6, 0, 50]))
    assert w[1].item() == 0.0 and w[0].item() == pytest.approx(1 / math.log(1e6 + 0.001), rel=1e-6)
    with pytest.raises(ValueError, match="not fractions"):
        class_weights(SEMANTIC_KITTI_FREQUENCIES / SEMANTIC_KITTI_FREQUENCIES.sum())
    with pytest.raises(ValueError, match=">= 0"):
        class_weights([10.0, -1.0])
    with pytest.raises(ValueError, match=r"\(C,\)"):
        class_weights(np.ones((2, 3)))
    torch.testing.assert_close(class_weights(torch.tensor([100.0, 1000.0])), class_weights([100, 1000]))


def test_frequencies_from_targets_counts_by_hand():
    a = np.array([[0, 1, 255], [1, 1, 19]], dtype=np.uint8)
    b = torch.tensor([2, 255, 0], dtype=torch.uint8)
    counts = frequencies_from_targets([a, b])
    expected = np.zeros(20, dtype=np.int64)
    expected[[0, 1, 2, 19]] = [2, 3, 1, 1]
    np.testing.assert_array_equal(counts, expected)
    np.testing.assert_array_equal(frequencies_from_targets(a), [1, 3] + [0] * 17 + [1])
    assert frequencies_from_targets(np.full((2, 2), 255)).sum() == 0
    with pytest.raises(ValueError, match="found \\[20\\]"):
        frequencies_from_targets(np.array([0, 20, 3]))


def test_frequency_table_is_the_benchmarks():
    f = SEMANTIC_KITTI_FREQUENCIES
    assert f.shape == (20,) and f[0] == 5.41773033e9 and f[19] == 3.34146e5
    # stage 1's binary table in the release is (empty, Σ of the 19 classes)
    assert f[1:].sum() == pytest.approx(4.03113667e8, rel=1e-9)
