"""Training losses (paper §3.5, Eq. 6, and MonoScene's scene-class affinity losses).

Stage 2 is trained with three terms on the 256 x 256 x 32 output, all of which skip the
voxels whose target is 255 (invalid or unlabelled):

- `ce_ssc_loss`, Eq. 6: cross-entropy of the softmax over the 20 classes, each voxel
  weighted by the weight w_c of its target class (`class_weights`: w_c = 1 / ln(f_c + 0.001)
  with f_c the class's voxel count, after LMSCNet).
- `sem_scal_loss`, MonoScene's semantic scene-class affinity: for every class present in
  the target, how well the softmax probability p_c of that class scores as a soft
  prediction of the class, through its precision, recall and specificity.
- `geo_scal_loss`, MonoScene's geometric scene-class affinity: the same three terms for
  the binary split occupied / empty, with p_occ = 1 - p_empty.

`ssc_loss` is their sum (the release's weights, all 1), the loss of VoxFormer and of the
LMSCNet* baseline.

Stage 1 (§3.3, depth correction) is trained with `occupancy_bce_loss`: binary
cross-entropy of the occupancy network's two logits against the 1:2 (128 x 128 x 16)
target read as occupied (train id 1..19) / empty (0), 255 ignored.

The scene-class affinity terms follow MonoScene, where each term is written as a binary
cross-entropy of a ratio against 1, i.e. -log(ratio). Statistics are pooled over every
voxel of the batch, as in MonoScene (not averaged per sample). Where this module departs
from MonoScene or from the VoxFormer release, the function's docstring says so.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from voxformer_edu.kitti import IGNORE, N_CLASSES

__all__ = [
    "SEMANTIC_KITTI_FREQUENCIES", "frequencies_from_targets", "class_weights", "ce_ssc_loss", "sem_scal_loss",
    "geo_scal_loss", "ssc_loss", "occupancy_bce_loss",
]

# SemanticKITTI voxel counts per train id 0..19 over the training split (the table LMSCNet,
# MonoScene and VoxFormer use): 0 empty, 1 car, ..., 19 traffic-sign.
SEMANTIC_KITTI_FREQUENCIES = np.array(
    [
        5.41773033e9, 1.57835390e7, 1.25136e5, 1.18809e5, 6.46799e5,
        8.21951e5, 2.62978e5, 2.83696e5, 2.0475e5, 6.16887030e7,
        4.502961e6, 4.488365e7, 2.269923e6, 5.68402180e7, 1.57196520e7,
        1.58442623e8, 2.061623e6, 3.69705220e7, 1.151988e6, 3.34146e5,
    ],
    dtype=np.float64,
)


# ----------------------------------------------------------------------------------------
# Class weights


def frequencies_from_targets(targets, n_classes: int = N_CLASSES) -> np.ndarray:
    """Voxel count of every class over a set of targets (255 is not counted).

    Args:
        targets: one array/tensor of any shape giving train ids (0..n_classes-1, or 255
            for ignored voxels), or an iterable of such arrays/tensors (for example the
            targets of every training frame).
        n_classes: number of classes (20 for SemanticKITTI).

    Returns:
        int64 array of shape (n_classes,): the count of each class, ready for
        `class_weights`.

    Raises:
        ValueError: a value that is neither a class id nor 255.
    """
    if isinstance(targets, (np.ndarray, torch.Tensor)):
        targets = [targets]
    counts = np.zeros(n_classes, dtype=np.int64)
    for target in targets:
        if isinstance(target, torch.Tensor):
            target = target.detach().cpu().numpy()
        ids = np.asarray(target).reshape(-1).astype(np.int64)
        ids = ids[ids != IGNORE]
        if ids.size and (ids.min() < 0 or ids.max() >= n_classes):
            bad = np.unique(ids[(ids < 0) | (ids >= n_classes)])
            raise ValueError(
                f"frequencies_from_targets: targets must hold 0..{n_classes - 1} or {IGNORE}, "
                f"found {bad[:10].tolist()}"
            )
        counts += np.bincount(ids, minlength=n_classes)
    return counts


def class_weights(frequencies) -> torch.Tensor:
    """Per-class weights of Eq. 6: w_c = 1 / ln(f_c + 0.001) (LMSCNet's rule).

    f_c is the raw voxel count of class c, not a fraction: LMSCNet, MonoScene and VoxFormer
    all apply the formula to the counts of `SEMANTIC_KITTI_FREQUENCIES` as they are.
    (Normalising the counts to sum 1 first would make every ln negative and every weight
    negative, so fractions are refused.) The VoxFormer release hard-codes these weights
    times 10, rounded to three decimals (0.446 for empty, ..., 0.786 for traffic-sign);
    under `ce_ssc_loss`'s weighted mean a common factor cancels.

    Args:
        frequencies: array/tensor of shape (C,) giving the voxel count of each class
            (>= 0; from `frequencies_from_targets` or `SEMANTIC_KITTI_FREQUENCIES`).

    Returns:
        float32 tensor of shape (C,). A class with count 0 gets weight 0: it never occurs
        in the data the counts came from (the formula would give a negative weight).

    Raises:
        ValueError: a negative count, or a count strictly between 0 and 1 (a fraction).
    """
    f = np.asarray(frequencies.detach().cpu() if isinstance(frequencies, torch.Tensor) else frequencies,
                   dtype=np.float64)
    if f.ndim != 1:
        raise ValueError(f"class_weights: frequencies must have shape (C,), got {f.shape}")
    if (f < 0).any():
        raise ValueError("class_weights: frequencies must be voxel counts >= 0")
    if ((f > 0) & (f < 1)).any():
        raise ValueError(
            "class_weights: frequencies must be raw voxel counts, not fractions "
            "(1 / ln(f + 0.001) is negative for f < 1)"
        )
    w = np.zeros_like(f)
    seen = f > 0
    w[seen] = 1.0 / np.log(f[seen] + 0.001)
    return torch.from_numpy(w).float()


# ----------------------------------------------------------------------------------------
# Shared helpers


def _check_logits_target(logits: torch.Tensor, target: torch.Tensor, name: str) -> None:
    """Shape and dtype checks shared by the stage-2 losses."""
    if logits.ndim != 5:
        raise ValueError(f"{name}: logits must have shape (B, C, X, Y, Z), got {tuple(logits.shape)}")
    if target.shape != logits.shape[:1] + logits.shape[2:]:
        raise ValueError(
            f"{name}: target has shape {tuple(target.shape)}, expected "
            f"{tuple(logits.shape[:1] + logits.shape[2:])} (logits without the class axis)"
        )
    if target.dtype.is_floating_point or target.dtype == torch.bool:
        raise TypeError(f"{name}: target must hold integer train ids, got {target.dtype}")


def _probabilities(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the class axis, computed in at least float32 (half logits are promoted)."""
    return F.softmax(logits.to(torch.promote_types(logits.dtype, torch.float32)), dim=1)


def _neg_log(ratio: torch.Tensor) -> torch.Tensor:
    """-log(ratio) for ratios in [0, 1]: MonoScene's binary cross-entropy against 1.

    The ratio is clamped into [tiny, 1] (tiny: the smallest normal number of its dtype)
    so that rounding above 1 gives 0 and a ratio of 0 gives a large finite value with a
    zero gradient instead of inf and NaN. (torch's binary_cross_entropy caps the term at
    100; the cap here is 87.3 in float32.)
    """
    return -torch.log(ratio.clamp(min=torch.finfo(ratio.dtype).tiny, max=1.0))


def _safe_divide(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """num / den where den > 0; elsewhere 0, with finite gradients."""
    return num / den.clamp(min=torch.finfo(den.dtype).tiny) * (den > 0)


# ----------------------------------------------------------------------------------------
# Stage 2


def ce_ssc_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor | None) -> torch.Tensor:
    """Eq. 6: class-weighted cross-entropy over the voxels whose target is not 255.

    L = Σ_k w_{t_k} · (-log softmax(y_k)_{t_k}) / Σ_k w_{t_k}, the sum over voxels k of the
    whole batch with t_k != 255: torch's weighted mean (`F.cross_entropy` with `weight`,
    `ignore_index=255`, `reduction="mean"`). The VoxFormer release divides by the number
    of voxels instead of Σ w; the weighted mean keeps the loss on the scale of an
    unweighted cross-entropy whatever the weights' scale.

    Args:
        logits: Tensor of shape (B, C, X, Y, Z) giving unnormalised class scores.
        target: Tensor of shape (B, X, Y, Z) giving integer train ids 0..C-1, or 255 for
            ignored voxels (any integer dtype: uint8 as read from disk is fine).
        class_weights: Tensor of shape (C,) giving w_c >= 0 (from `class_weights`), or None
            for equal weights.

    Returns:
        Scalar tensor. 0 (with a zero gradient) when every voxel is ignored.
    """
    _check_logits_target(logits, target, "ce_ssc_loss")
    C = logits.shape[1]
    if class_weights is not None:
        if class_weights.shape != (C,):
            raise ValueError(f"ce_ssc_loss: class_weights has shape {tuple(class_weights.shape)}, expected ({C},)")
        class_weights = class_weights.to(device=logits.device, dtype=logits.dtype)
    target = target.long()
    valid = target != IGNORE
    # 1. Summed weighted negative log-likelihood of the target class (255 skipped).
    loss_sum = F.cross_entropy(logits, target, weight=class_weights, ignore_index=IGNORE, reduction="sum")
    # 2. The normaliser: the summed weight of the voxels that count.
    safe_target = torch.where(valid, target, 0)
    if class_weights is None:
        weight_sum = valid.sum().to(loss_sum.dtype)
    else:
        weight_sum = (class_weights[safe_target] * valid).sum()
    # 3. Weighted mean; 0 / 0 (nothing to learn from) is 0.
    return _safe_divide(loss_sum, weight_sum)


def sem_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's semantic scene-class affinity loss.

    With p_c the softmax probability of class c and t the target, over the voxels with
    t != 255 (pooled over the batch):

        precision_c   = Σ p_c [t = c] / Σ p_c
        recall_c      = Σ p_c [t = c] / Σ [t = c]
        specificity_c = Σ (1 - p_c) [t != c] / Σ [t != c]

    and L = mean over the classes c present in the target of
    -log precision_c - log recall_c - log specificity_c, each term kept only when its
    denominator is > 0 (specificity is undefined when c is the only class present). Class
    0 (empty) counts like any other class, as in MonoScene.

    Departures from MonoScene: when no voxel is labelled (every target 255) MonoScene's
    mean over zero present classes is 0 / 0; here the loss is 0. -log is capped as in
    `_neg_log`.

    Args:
        logits: Tensor of shape (B, C, X, Y, Z) giving unnormalised class scores.
        target: Tensor of shape (B, X, Y, Z) giving integer train ids 0..C-1, or 255 for
            ignored voxels.

    Returns:
        Scalar tensor (float32, or float64 for float64 logits), >= 0.
    """
    _check_logits_target(logits, target, "sem_scal_loss")
    B, C, X, Y, Z = logits.shape
    # 1. Class probabilities and target, flattened over voxels; ignored voxels masked out.
    probs = _probabilities(logits).reshape(B, C, X * Y * Z)  # (B, C, K)
    target = target.long().reshape(B, X * Y * Z)  # (B, K)
    valid = (target != IGNORE).to(probs.dtype)  # (B, K)
    safe_target = torch.where(target != IGNORE, target, 0)  # (B, K), ignored -> 0, masked by `valid`
    # 2. Per-class sums over the valid voxels.
    p_of_target = probs.gather(1, safe_target[:, None]).squeeze(1) * valid  # (B, K): p_t at each voxel
    tp = torch.zeros(C, dtype=probs.dtype, device=probs.device).index_add(
        0, safe_target.reshape(-1), p_of_target.reshape(-1)
    )  # (C,) Σ p_c [t = c]
    n_c = torch.zeros(C, dtype=probs.dtype, device=probs.device).index_add(
        0, safe_target.reshape(-1), valid.reshape(-1)
    )  # (C,) Σ [t = c]
    sum_p = torch.einsum("bck,bk->c", probs, valid)  # (C,) Σ p_c
    n_valid = valid.sum()
    n_other = n_valid - n_c  # (C,) Σ [t != c]
    true_negative = n_other - (sum_p - tp)  # (C,) Σ (1 - p_c) [t != c]
    # 3. The three ratios, each -log'd where its denominator is > 0.
    present = n_c > 0
    loss_c = (
        _neg_log(_safe_divide(tp, sum_p)) * (sum_p > 0)
        + _neg_log(_safe_divide(tp, n_c)) * present
        + _neg_log(_safe_divide(true_negative, n_other)) * (n_other > 0)
    )  # (C,)
    # 4. Mean over the classes present in the target (0 when none is).
    return _safe_divide((loss_c * present).sum(), present.sum().to(probs.dtype))


def geo_scal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MonoScene's geometric scene-class affinity loss (occupied vs empty).

    With p_occ = 1 - p_0 (p_0: softmax probability of class 0, empty), occupied target
    o = [t not in {0, 255}], over the voxels with t != 255 (pooled over the batch):

        precision   = Σ p_occ o / Σ p_occ
        recall      = Σ p_occ o / Σ o
        specificity = Σ (1 - p_occ)(1 - o) / Σ (1 - o)

    L = -log precision - log recall - log specificity (a sum, not a mean).

    Departures from MonoScene, which computes the three ratios unconditionally: precision
    and recall are kept only when the target has occupied voxels, specificity only when
    it has empty ones. (MonoScene gives NaN for a target with no occupied or no empty
    voxel, and for an all-empty target a precision of exactly 0.) Every voxel ignored: 0.

    Args:
        logits: Tensor of shape (B, C, X, Y, Z) giving unnormalised class scores; class 0
            is empty.
        target: Tensor of shape (B, X, Y, Z) giving integer train ids 0..C-1, or 255 for
            ignored voxels.

    Returns:
        Scalar tensor, >= 0.
    """
    _check_logits_target(logits, target, "geo_scal_loss")
    # 1. Occupancy probability and target over the valid voxels.
    p_empty = _probabilities(logits)[:, 0]  # (B, X, Y, Z)
    p_occ = 1.0 - p_empty
    target = target.long()
    valid = (target != IGNORE).to(p_occ.dtype)
    occupied = ((target != 0) & (target != IGNORE)).to(p_occ.dtype)
    empty = valid - occupied
    # 2. Sums over the valid voxels.
    tp = (p_occ * occupied).sum()
    sum_p = (p_occ * valid).sum()
    n_occ = occupied.sum()
    n_empty = empty.sum()
    true_negative = (p_empty * empty).sum()
    # 3. The three terms, each only where it is defined.
    has_occ = n_occ > 0
    return (
        _neg_log(_safe_divide(tp, sum_p)) * (has_occ & (sum_p > 0))
        + _neg_log(_safe_divide(tp, n_occ)) * has_occ
        + _neg_log(_safe_divide(true_negative, n_empty)) * (n_empty > 0)
    )


# ----------------------------------------------------------------------------------------
# Stage 1


def ssc_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor) -> dict[str, torch.Tensor]:
    """The release's stage-2 loss: ce_ssc + sem_scal + geo_scal (weights 1).

    Args:
        logits: Tensor of shape (B, 20, X, Y, Z) giving the model's class scores.
        target: integer Tensor of shape (B, X, Y, Z) giving train ids, 255 ignored.
        class_weights: Tensor of shape (20,) giving Eq. 6's w_c.

    Returns:
        {"loss": the sum, "ce_ssc", "sem_scal", "geo_scal": its terms}, scalar tensors.
    """
    parts = {
        "ce_ssc": ce_ssc_loss(logits, target, class_weights),
        "sem_scal": sem_scal_loss(logits, target),
        "geo_scal": geo_scal_loss(logits, target),
    }
    return {"loss": sum(parts.values()), **parts}


def occupancy_bce_loss(logits: torch.Tensor, target: torch.Tensor, pos_weight: float | None = None) -> torch.Tensor:
    """Stage-1 loss: binary cross-entropy of the occupancy at 1:2, 255 ignored.

    The occupancy network gives two logits per voxel (empty, occupied), as LMSCNet's head
    does. Softmax over two logits is a sigmoid of their difference, so
    p_occ = sigmoid(l_1 - l_0) and the loss is the binary cross-entropy

        L = mean over voxels with t != 255 of  -[pw · o · log p_occ + (1 - o) · log(1 - p_occ)],

    o = [t not in {0, 255}], pw = `pos_weight` (1 when None): torch's
    `binary_cross_entropy_with_logits` with `pos_weight`, averaged over the counted voxels.
    (The VoxFormer release trains stage 1 with class weights (1 - α, α), α = 0.54, divided
    by the voxel count: that is (1 - α) times this loss with pos_weight = α / (1 - α).)

    Args:
        logits: Tensor of shape (B, 2, X, Y, Z) giving the logits of empty (channel 0) and
            occupied (channel 1), as returned by `occupancy.OccupancyNet`.
        target: Tensor of shape (B, X, Y, Z) giving 1:2 train ids (0 empty, 1..19
            occupied, 255 ignored; from `kitti.downsample_target`), or a bool occupancy.
        pos_weight: weight of the occupied term (> 0), or None for 1.

    Returns:
        Scalar tensor. 0 (with a zero gradient) when every voxel is ignored.
    """
    if logits.ndim != 5 or logits.shape[1] != 2:
        raise ValueError(f"occupancy_bce_loss: logits must have shape (B, 2, X, Y, Z), got {tuple(logits.shape)}")
    if target.shape != logits.shape[:1] + logits.shape[2:]:
        raise ValueError(
            f"occupancy_bce_loss: target has shape {tuple(target.shape)}, expected "
            f"{tuple(logits.shape[:1] + logits.shape[2:])}"
        )
    if target.dtype.is_floating_point:
        raise TypeError(f"occupancy_bce_loss: target must hold integer train ids or bools, got {target.dtype}")
    if pos_weight is not None and not pos_weight > 0:
        raise ValueError(f"occupancy_bce_loss: pos_weight must be > 0, got {pos_weight}")
    # 1. One logit per voxel: log-odds of occupied.
    logit_occ = logits[:, 1] - logits[:, 0]  # (B, X, Y, Z)
    # 2. Occupancy target and the voxels that count.
    target = target.long()
    valid = target != IGNORE
    occupied = (valid & (target != 0)).to(logit_occ.dtype)
    pw = None if pos_weight is None else torch.tensor(pos_weight, dtype=logit_occ.dtype, device=logit_occ.device)
    # 3. Mean binary cross-entropy over the valid voxels (ignored ones contribute 0).
    per_voxel = F.binary_cross_entropy_with_logits(logit_occ, occupied, pos_weight=pw, reduction="none")
    return _safe_divide((per_voxel * valid).sum(), valid.sum().to(per_voxel.dtype))
