"""What every model of the pipeline says about itself: what it reads from a batch, what it
is trained against, its loss and its prediction (paper Fig. 2; the models of `checkpoint.MODELS`).

    model          reads                               trained against    loss                 predicts (scored against)
    occupancy      m_in                                target_1_2         occupancy BCE        M_out, bool 128 x 128 x 16 (target_1_2)
    lmscnet        m_in                                its output grid's  ssc_loss (Eq. 6 +)   train ids 256 x 256 x 32 (target)
    voxformer-s/t  images, P2, Tr, lidar_to_frame,     its output grid's  ssc_loss (Eq. 6 +)   train ids 256 x 256 x 32 (target)
                   m_out

The trainer, the evaluation and the pipeline call these methods and never ask which
model they hold. A batch is a dict of collated dataset items (`data`), on any device: a
model moves what it reads onto its own.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from voxformer_edu import losses
from voxformer_edu.grid import BENCHMARK_GRID

__all__ = ["PipelineModel", "SemanticModel", "target_key", "upsample_to_benchmark"]


def target_key(output_shape) -> str:
    """The item key of the target at a model's output grid: "target" (256 x 256 x 32) or
    "target_1_2" (128 x 128 x 16, `kitti.downsample_target`)."""
    shape = tuple(output_shape)
    if shape == BENCHMARK_GRID.shape:
        return "target"
    if shape == BENCHMARK_GRID.downsample(2).shape:
        return "target_1_2"
    raise ValueError(f"no target at the output grid {shape}: train at {BENCHMARK_GRID.shape} or at 1:2")


def upsample_to_benchmark(grid: Tensor) -> Tensor:
    """Nearest upsampling of the last three axes to the benchmark grid 256 x 256 x 32.

    Every voxel of a coarser grid is repeated over the fine voxels it covers (a 2 x 2 x 2
    block at 1:2, the blocks of `kitti.downsample_target`). On labels this is the
    nearest upsampling of the argmax, which equals the argmax of nearest-upsampled logits.

    Args:
        grid: Tensor of shape (..., X, Y, Z) giving per-voxel values (train ids
            (B, X, Y, Z), or logits (B, C, X, Y, Z)) on a grid whose sizes divide
            (256, 256, 32); indexed [x, y, z] in the LiDAR frame.

    Returns:
        Tensor of shape (..., 256, 256, 32), same dtype: the input itself when it is
        already at 256 x 256 x 32.
    """
    full = BENCHMARK_GRID.shape
    if grid.ndim < 3 or any(g % n for g, n in zip(full, grid.shape[-3:])):
        raise ValueError(f"upsample_to_benchmark: the last three sizes must divide {full}, got {tuple(grid.shape)}")
    for axis, (g, n) in zip((-3, -2, -1), zip(full, grid.shape[-3:])):
        if g != n:
            grid = grid.repeat_interleave(g // n, dim=axis)
    return grid


class PipelineModel(nn.Module):
    """The methods the trainer, `evaluation` and `pipeline` call on a model.

    A subclass sets `kind` (its key in `checkpoint.MODELS`), `reads` (the batch keys its
    `inputs_of` uses) and `scored_against` (the target its prediction is compared with),
    and implements `inputs_of`, `loss` and `predict_batch`; its `config.output_shape`
    gives the grid of its logits. The trainer calls `model(*net.inputs_of(batch))`, so that
    a DistributedDataParallel wrapper sees the forward pass.
    """

    kind: str = ""
    reads: tuple[str, ...] = ()
    scored_against: str = "target"
    score_keys: tuple[str, ...] = ("iou", "precision", "recall")  # the scores its training validation prints
    class_weighted = False  # its loss weighs the classes by Eq. 6's w_c (counted from the training targets)

    @property
    def device(self) -> torch.device:
        """Where the model's parameters are."""
        return next(self.parameters()).device

    @property
    def target_key(self) -> str:
        """The batch key of the target on the grid of its logits (what `loss` compares with)."""
        return target_key(self.config.output_shape)

    def inputs_of(self, batch: dict) -> tuple:
        """The arguments of `forward` from a collated batch, on the model's device."""
        raise NotImplementedError

    def logits_of(self, batch: dict) -> Tensor:
        """The forward pass on a collated batch: Tensor (B, C, *config.output_shape)."""
        return self(*self.inputs_of(batch))

    def prepare_training(self) -> None:
        """What the model sets up before its first training step (nothing, unless it says so)."""

    def loss(self, logits: Tensor, target: Tensor, class_weights: Tensor | None = None,
             pos_weight: float | None = None) -> dict[str, Tensor]:
        """{"loss": the training loss, and its named terms}, scalar tensors."""
        raise NotImplementedError

    def predict_batch(self, batch: dict) -> Tensor:
        """The model's prediction of a collated batch, on the grid of `scored_against`."""
        raise NotImplementedError


class SemanticModel(PipelineModel):
    """A model that predicts the 20 classes, trained with the release's stage-2 loss and
    scored on the benchmark grid like the benchmark (LMSCNet* and VoxFormer)."""

    scored_against = "target"
    score_keys = ("iou", "precision", "recall", "miou")
    class_weighted = True

    def loss(self, logits: Tensor, target: Tensor, class_weights: Tensor | None = None,
             pos_weight: float | None = None) -> dict[str, Tensor]:
        """`losses.ssc_loss` (ce_ssc weighted by `class_weights` + sem_scal + geo_scal)."""
        if class_weights is None or pos_weight is not None:
            raise ValueError(f"{self.kind}: its loss needs class_weights (Eq. 6) and takes no pos_weight")
        return losses.ssc_loss(logits, target, class_weights)

    @torch.no_grad()
    def predict_batch(self, batch: dict) -> Tensor:
        """int64 Tensor (B, 256, 256, 32): the argmax class 0..19 of every voxel, nearest-upsampled
        from a coarser output grid (`upsample_to_benchmark`), on the model's device."""
        return upsample_to_benchmark(self.logits_of(batch).argmax(1))  # (B, 256, 256, 32)
