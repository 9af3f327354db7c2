"""Training (paper §4.1 "implementation details"): one loop for the four models of
`checkpoint.MODELS`, in one process or in many (DistributedDataParallel).

AdamW (lr 2e-4, weight decay 0.01), gradient clipping at 35, a cosine schedule after a
linear warm-up, fixed seeds, periodic validation with the benchmark's metrics, and
checkpoints written atomically (a temporary file, then a rename) that resume exactly:
a resumed run draws the same batches and the same random numbers (dropout included) as
an uninterrupted one. Checkpoints (`checkpoint.save_checkpoint`) name their model and hold
its config, so `pipeline.load_model` rebuilds it from the file alone; they also hold the
`TrainConfig`, the optimiser and the random-number state for `resume`.

"occupancy" trains Θ_occ (`occupancy.OccupancyNet`) to map M_in, the voxelized depth, to
the occupancy of the 1:2 ground truth with `losses.occupancy_bce_loss`. "lmscnet" gives the
same network a 20-class head and stage 2's loss: the paper's LMSCNet* baseline (semantics
from the pseudo point cloud alone, no image features), scored like stage 2.

"voxformer-s" and "voxformer-t" train VoxFormer (`model.VoxFormer`) from the images and
stage 1's occupancy M_out (128 x 128 x 16) with the release's loss, `losses.ssc_loss`
(ce_ssc + sem_scal + geo_scal), against the target
on the model's output grid: `target_1_2` (128 x 128 x 16) for `tiny`, the full
256 x 256 x 32 target for `paper`. M_out comes from one source (`VoxFormerTraining.m_out`):
a stage-1 model.pt run once per frame on M_in when training starts (kept in memory as
packed bits), or the folder of packed-bit files that `export.predict_proposals`
(`voxformer-edu predict` with a stage-1 checkpoint) writes once. Validation is always on
the benchmark grid 256 x 256 x 32 (every model's `predict_batch`, `evaluation.evaluate`),
with the benchmark's scores per range.

Each model has its own section of the config (`OccupancyTraining`, `LMSCNetTraining`,
`VoxFormerTraining`, made by `model_section`) with only the settings that apply to it.

Several GPUs, several machines. Under torchrun (`distributed.setup_world`) each process
runs on GPU LOCAL_RANK (or on the CPU) and `train` wraps the model in DistributedDataParallel, which averages the gradients of
all processes at every step. `batch_size` is per process: one step sees batch_size x
world-size samples, rank r taking every world-size-th sample of the `EpochSampler` order
from position r, so the batches stay a function of (seed, position) and a resumed run
continues exactly (with the same number of processes; with another number the sample
order still continues exactly, the dropout draws do not). Exactly means bit for bit on
the CPU at one thread (`OMP_NUM_THREADS=1`), with the same torch build and CPU. With more
threads, threaded kernels (convolutions, matrix products, elementwise ops on large
tensors) split their work by the thread count, and two 2-thread runs on a loaded machine
have been seen to differ in the last bits (`distributed.warm_up_mkl` removes one known
cause, not every one). CUDA's atomic additions
(in the backward pass of grid sampling, say) are not deterministic, so a GPU run repeats
itself only up to rounding. Only rank 0 prints and
writes checkpoints; validation frames are shared out among the ranks and their
confusion matrices summed. Without torchrun the same command trains in one process::

    # one machine, 4 GPUs (a step = 4 x batch_size samples)
    torchrun --nproc_per_node 4 -m voxformer_edu train --model voxformer-s --preset paper \\
        --dataset ROOT --train-sequences 00 01 02 03 04 05 06 07 09 10 --val-sequences 08 \\
        --proposals PROPOSALS --pretrained resnet50-0676ba61.pth --out checkpoints/stage2

    # two machines of 4 GPUs: the same command on both, --node_rank 0 on the machine at
    # HOST and --node_rank 1 on the other; OUT on a shared filesystem (rank 0 writes it,
    # every rank reads it on --resume)
    torchrun --nnodes 2 --node_rank 0 --nproc_per_node 4 --master_addr HOST --master_port 29500 \\
        -m voxformer_edu train --model voxformer-s ...

    # the same without fixing the node ranks (c10d rendezvous; run it on both machines)
    torchrun --nnodes 2 --nproc_per_node 4 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        --rdzv_id stage2 -m voxformer_edu train --model voxformer-s ...

    # two CPU processes (gloo), to try it on a laptop
    OMP_NUM_THREADS=1 torchrun --nproc_per_node 2 -m voxformer_edu train --model occupancy ...

`python -m torch.distributed.run` is the same as `torchrun`.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.distributed as tdist
from tqdm import tqdm

from voxformer_edu import distributed, files, kitti, losses
from voxformer_edu.checkpoint import (_first_line, build_model, load_checkpoint, load_model, model_config,
                                     portable_path, resolve_recorded_path, save_checkpoint)
from voxformer_edu.data import SemanticKittiSSC, frames_for, packed_m_out
from voxformer_edu.distributed import World
from voxformer_edu.evaluation import evaluate, scalar_scores

__all__ = ["ModelTraining", "OccupancyTraining", "LMSCNetTraining", "VoxFormerTraining", "SECTIONS", "model_section",
           "recipe", "TrainConfig", "CLASS_WEIGHTS", "ConfigError", "check_config", "configured_model", "canonical_config",
           "recorded_config", "config_from_record", "lr_at", "EpochSampler", "stage2_class_weights", "make_optimizer", "TrainingDiverged",
           "train"]

CLASS_WEIGHTS = ("semantickitti", "dataset")  # the sources of Eq. 6's class weights


class ModelTraining:
    """What to train: one section per model of `checkpoint.MODELS`, each with only the fields
    that apply to it (`OccupancyTraining`, `LMSCNetTraining`, `VoxFormerTraining`), so that
    a setting of one model cannot be given to another. The attributes below are what a
    section without such a field reads as."""

    kind: str  # the key of `checkpoint.MODELS` it trains
    preset: str  # a preset classmethod of the model's config
    options: dict  # fields of the preset's config to replace
    pos_weight = None  # the occupancy BCE's weight of occupied voxels (`OccupancyTraining`)
    class_weights = None  # Eq. 6's class weights (the semantic models)
    m_out = None  # VoxFormer's source of M_out
    pretrained = None  # VoxFormer's paper preset: local torchvision ResNet-50 weights

    def model_config(self):
        """The config of the model it trains: its preset's, with `options` replaced."""
        config = model_config(self.kind, self.preset, self.pretrained)
        if not isinstance(self.options, dict):
            raise TypeError(f"a dict of model config fields is needed, got a {type(self.options).__name__}")
        if "frame_offsets" in self.options:
            raise ValueError("frame_offsets follow the model (voxformer-s or voxformer-t), not an option")
        return replace(config, **self.options)


@dataclass
class OccupancyTraining(ModelTraining):
    """Stage 1, Θ_occ (`occupancy.OccupancyNet`): M_in -> the occupancy of the 1:2 target,
    trained with `losses.occupancy_bce_loss`."""

    preset: str = "tiny"  # a preset classmethod of `OccupancyConfig` ("tiny", "paper")
    options: dict = field(default_factory=dict)  # fields of the preset's config to replace
    pos_weight: float | None = None  # weight of occupied voxels in the BCE (None: 1)
    kind: ClassVar[str] = "occupancy"


@dataclass
class LMSCNetTraining(ModelTraining):
    """The LMSCNet* baseline (`occupancy.LMSCNet`): M_in -> 20 classes, trained with stage 2's loss."""

    preset: str = "tiny"  # a preset classmethod of `LMSCNetConfig` ("tiny", "paper")
    options: dict = field(default_factory=dict)  # fields of the preset's config to replace
    class_weights: str = "semantickitti"  # Eq. 6's w_c from "semantickitti" or "dataset" (see `TrainConfig`)
    kind: ClassVar[str] = "lmscnet"


@dataclass
class VoxFormerTraining(ModelTraining):
    """VoxFormer-S, or VoxFormer-T with `temporal` (`model.VoxFormer`): the images and stage 1's
    M_out -> 20 classes, trained with `losses.ssc_loss`."""

    m_out: str = ""  # where M_out comes from: a stage-1 model.pt (run once per frame when training starts) or
    # the root of `export.predict_proposals`' files (sequences/XX/proposals/NNNNNN.bin)
    temporal: bool = False  # VoxFormer-T: the current image and 4 earlier ones (`model.OFFSETS_T`)
    preset: str = "tiny"  # a preset classmethod of `VoxFormerConfig` ("tiny", "small", "lite0", "paper")
    options: dict = field(default_factory=dict)  # fields of the preset's config to replace, e.g. {"n_self": 0}
    class_weights: str = "semantickitti"  # Eq. 6's w_c from "semantickitti" or "dataset" (see `TrainConfig`)
    pretrained: str | None = None  # paper preset: local torchvision ResNet-50 weights (.pth)

    @property
    def kind(self) -> str:
        """"voxformer-t" with `temporal`, else "voxformer-s"."""
        return "voxformer-t" if self.temporal else "voxformer-s"


SECTIONS = {"occupancy": OccupancyTraining, "lmscnet": LMSCNetTraining, "voxformer-s": VoxFormerTraining,
            "voxformer-t": VoxFormerTraining}  # the section of each model
_KIND_FIELDS = {"voxformer-s": {"temporal": False}, "voxformer-t": {"temporal": True}}  # what a kind fixes in it


def model_section(kind: str, **fields) -> ModelTraining:
    """The section that trains model `kind` (a key of `checkpoint.MODELS`) with `fields`.

    Raises:
        ConfigError: an unknown kind, or a field the model does not have (it names both).
    """
    if kind not in SECTIONS:
        raise ConfigError("model", f"TrainConfig.model must be one of {list(SECTIONS)}, got {kind!r}")
    section, fixed = SECTIONS[kind], _KIND_FIELDS.get(kind, {})
    names = {f.name for f in dataclasses.fields(section)} - set(fixed)
    extra = sorted(set(fields) - names)
    if extra:
        raise ConfigError(f"model.{extra[0]}", f"TrainConfig.model.{extra[0]} does not apply to model {kind!r} "
                                               f"(its settings: {', '.join(sorted(names))})")
    return section(**fields, **fixed)


def recipe(kind: str, preset: str, **fields) -> ModelTraining:
    """The section that trains `kind` at `preset` with the recipe of that size: Eq. 6's
    class weights (where the model has them) counted from the training targets ("dataset")
    for the tiny preset and taken from SemanticKITTI's table ("semantickitti") for the
    others, unless `fields` give them (see `TrainConfig`)."""
    if kind in SECTIONS and "class_weights" in {f.name for f in dataclasses.fields(SECTIONS[kind])}:
        fields.setdefault("class_weights", "dataset" if preset == "tiny" else "semantickitti")
    return model_section(kind, preset=preset, **fields)


@dataclass
class TrainConfig:
    """What to train, on what, and how; the model's own shape lives in its stage's config.

    `model` is the section of the model to train (`model_section`). The other fields
    default to the paper's optimiser and schedule. Eq. 6's class weights of the semantic
    models: "semantickitti" uses the voxel counts of SemanticKITTI's training split that the
    release hard-codes (`losses.SEMANTIC_KITTI_FREQUENCIES`): on that dataset they are the
    training targets' own frequencies, and counting them again would read every label file
    first. "dataset" counts the training targets at the output grid
    (`losses.frequencies_from_targets`), what the tiny preset's recipe uses and what the
    committed CPU models were trained with (`--class-weights dataset`): they train on the
    synthetic scenes of `synth` and the bundled sample, whose class mix is not KITTI's.
    """

    model: ModelTraining = field(default_factory=OccupancyTraining)  # what to train (`model_section`)
    dataset: str = "data"  # SemanticKITTI-layout root
    train_sequences: tuple[str, ...] = ("00",)  # sequences to train on
    val_sequences: tuple[str, ...] = ()  # sequences to validate on (none: no validation)
    depth_dir: str = "depth"  # per-frame depth maps (.npy) under each sequence (stage 1, and stage 2's M_in)
    steps: int = 1000  # optimiser steps in all
    batch_size: int = 1  # samples per step and process (a step sees batch_size x world size)
    lr: float = 2e-4  # peak learning rate (paper: 2e-4)
    weight_decay: float = 0.01  # AdamW weight decay
    grad_clip: float = 35.0  # max gradient norm (the release's value)
    warmup_steps: int = 500  # linear warm-up from lr/3 to lr, then cosine down to lr * min_lr_ratio
    min_lr_ratio: float = 1e-3  # final learning rate as a fraction of lr
    seed: int = 0  # seeds the model's initialisation, the batch order and dropout
    checkpoint_every: int = 100  # steps between checkpoints
    val_every: int = 500  # steps between validations (also at the end)
    out: str = "checkpoints/run"  # folder of checkpoint.pt and the final model.pt


class ConfigError(ValueError):
    """A `TrainConfig` field holds a value the trainer refuses; `field` names it, and the
    message names it as "TrainConfig.<field>" (the command line shows its option there,
    `--grad-clip` for grad_clip)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def _check_number(cfg, name: str, low: float, strict: bool, integer: bool = False,
                  infinite: bool = False, high: float | None = None, hint: str = "", prefix: str = "") -> None:
    value = getattr(cfg, name)
    name = prefix + name
    kind = "an integer" if integer else "a number"
    is_number = isinstance(value, int) if integer else isinstance(value, (int, float))
    ok = is_number and not isinstance(value, bool) and not math.isnan(value)
    ok = ok and (value > low if strict else value >= low) and (infinite or math.isfinite(value))
    ok = ok and (high is None or value <= high)
    if not ok:
        bound = f"{'>' if strict else '>='} {low:g}" + (f" and <= {high:g}" if high is not None else "")
        raise ConfigError(name, f"TrainConfig.{name} must be {kind} {bound}, got {value!r}{hint}")


def check_config(cfg: TrainConfig) -> None:
    """Errors that would otherwise surface late (after the data is prepared), or never (a
    setting that trains silently wrong: a negative gradient clip ascends the loss, a NaN
    one writes NaN weights), by field (`ConfigError`; a field of the model section is
    named "model.<field>")."""
    section = cfg.model
    if not isinstance(section, ModelTraining):
        raise ConfigError("model", f"TrainConfig.model must be a model section (`train.model_section`), "
                                   f"got {section!r}")
    if section.class_weights is not None and section.class_weights not in CLASS_WEIGHTS:
        raise ConfigError("model.class_weights", f"TrainConfig.model.class_weights must be one of {CLASS_WEIGHTS}, "
                                                 f"got {section.class_weights!r}")
    try:
        model_config(section.kind, section.preset, section.pretrained)  # the preset exists (and takes `pretrained`)
    except ValueError as exc:
        name = "pretrained" if "pretrained" in str(exc) else "preset"
        raise ConfigError(f"model.{name}", f"TrainConfig.model.{name}: {exc}") from None
    try:
        section.model_config().check()  # the options name fields of the model's config, consistently
    except (TypeError, ValueError) as exc:
        raise ConfigError("model.options", f"TrainConfig.model.options {section.options}: {_first_line(exc)}") \
            from None
    if section.pos_weight is not None:
        _check_number(section, "pos_weight", 0, strict=True, prefix="model.")
    if section.m_out is not None and not section.m_out:
        raise ConfigError("model.m_out", "TrainConfig.model.m_out: VoxFormer needs a source of M_out, a stage-1 "
                                         "checkpoint or a folder of proposals")
    for name in ("steps", "batch_size", "checkpoint_every", "val_every"):
        _check_number(cfg, name, 1, strict=False, integer=True)
    for name in ("warmup_steps", "seed"):
        _check_number(cfg, name, 0, strict=False, integer=True)
    _check_number(cfg, "lr", 0, strict=True)
    _check_number(cfg, "weight_decay", 0, strict=False)
    _check_number(cfg, "min_lr_ratio", 0, strict=False, high=1)
    _check_number(cfg, "grad_clip", 0, strict=True, infinite=True, hint=" (inf: no clipping)")
    for name in ("train_sequences", "val_sequences"):
        try:
            kitti.sequence_names(getattr(cfg, name))
        except ValueError as exc:
            raise ConfigError(name, f"TrainConfig.{name}: {exc}") from None
    if not cfg.train_sequences:
        raise ConfigError("train_sequences", "TrainConfig.train_sequences: no sequence to train on")


def _absolute(path: str | None) -> str | None:
    return None if path is None else str(Path(path).resolve())


def configured_model(cfg: TrainConfig):
    """The config of the model `cfg` trains (`ModelTraining.model_config`)."""
    return cfg.model.model_config()


def canonical_config(cfg: TrainConfig) -> TrainConfig:
    """`cfg` with one spelling for each value: sequence ids as folder names ("0" and "00"
    are "00") and paths absolute, so that a resumed run given a relative path or sequence
    "8" is the same run."""
    section = cfg.model
    paths = {name: _absolute(getattr(section, name)) for name in ("m_out", "pretrained")
             if name in {f.name for f in dataclasses.fields(section)}}
    return replace(cfg, model=replace(section, **paths), dataset=_absolute(cfg.dataset), out=_absolute(cfg.out),
                   train_sequences=tuple(kitti.sequence_names(cfg.train_sequences)),
                   val_sequences=tuple(kitti.sequence_names(cfg.val_sequences)))


def recorded_config(cfg: TrainConfig) -> dict:
    """The training config as a checkpoint in `cfg.out` stores it: the canonical config as
    plain values, the model section with its "kind", and M_out's source as a
    `checkpoint.portable_path`, so that `predict` and `evaluate` find it from any working
    directory."""
    values = asdict(cfg)
    values["model"] = {"kind": cfg.model.kind, **values["model"]}
    values["model"].pop("temporal", None)  # the kind says it
    if cfg.model.m_out is not None:
        values["model"]["m_out"] = portable_path(cfg.model.m_out, cfg.out)
    return values


_FLAT_MODEL_FIELDS = ("preset", "model_options", "pos_weight", "class_weights", "pretrained", "stage1_checkpoint",
                      "proposals_dir")  # the model's settings in a train_config of the first layout (one flat dict)


def config_from_record(values: dict, path) -> TrainConfig:
    """The `TrainConfig` of a checkpoint's "train_config" (`recorded_config`; the first,
    flat layout is read too), paths resolved against the checkpoint's folder."""
    values = dict(values)
    model = values.pop("model")
    if isinstance(model, str):  # the flat layout: the model's settings beside the trainer's
        flat = {k: values.pop(k) for k in _FLAT_MODEL_FIELDS if k in values}
        flat.update(options=flat.pop("model_options", {}), m_out=flat.get("stage1_checkpoint") or flat.get("proposals_dir"))
        names = {f.name for f in dataclasses.fields(SECTIONS[model])} - {"temporal"}
        model = {"kind": model, **{k: v for k, v in flat.items() if k in names}}
    model = dict(model)
    if model.get("m_out") is not None:
        model["m_out"] = str(resolve_recorded_path(model["m_out"], path))
    return TrainConfig(model=model_section(model.pop("kind"), **model), **values)


def _saved_config(state: dict, path: Path) -> TrainConfig:
    """The canonical config of a checkpoint's training (paths resolved against its folder)."""
    try:
        return canonical_config(config_from_record(state["train_config"], path))
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: its train_config is not one of this version ({exc})") from None


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate of optimiser step `step` (0-based): linear warm-up, then cosine."""
    if step < cfg.warmup_steps:
        return cfg.lr * (1 / 3 + (2 / 3) * step / cfg.warmup_steps)
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


class EpochSampler(torch.utils.data.Sampler):
    """Indices of a dataset in the order of global sample `start` onwards.

    Epoch e is a permutation drawn from `seed + e`, so the order at any point of training
    is a function of (seed, position) alone: a resumed run continues exactly. Under
    DistributedDataParallel rank r of `world_size` takes the global positions
    start + r, start + r + world_size, ... (the `DistributedSampler` rule, rank::world_size).
    """

    def __init__(self, n: int, seed: int, start: int = 0, rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"EpochSampler: rank must lie in 0..{world_size - 1}, got {rank}")
        self.n, self.seed, self.start, self.rank, self.world_size = n, seed, start, rank, world_size

    def _global(self):
        position = self.start
        while True:
            epoch, offset = divmod(position, self.n)
            order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + epoch))
            for i in order[offset:].tolist():
                yield i
            position = (epoch + 1) * self.n

    def __iter__(self):
        for k, i in enumerate(self._global()):
            if k % self.world_size == self.rank:
                yield i


def stage2_class_weights(cfg: TrainConfig, frames: SemanticKittiSSC, key: str, world: World | None = None) -> torch.Tensor:
    """Eq. 6's class weights w_c for `cfg.model.class_weights` (see `TrainConfig`).

    Args:
        cfg: the run's configuration.
        frames: the training frames (read for "dataset" only; images need not be read).
        key: the item's target on the grid the loss sees, "target" or "target_1_2" (`protocol.target_key`).
        world: the processes sharing out the counting.

    Returns:
        float32 tensor (20,).
    """
    if cfg.model.class_weights == "semantickitti":
        return losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES)
    world = world or World()
    counts = losses.frequencies_from_targets(frames[i][key] for i in range(world.rank, len(frames), world.size))
    return losses.class_weights(distributed.sum_over_ranks(counts, world))


def _class_weights(cfg: TrainConfig, state: dict | None, key: str, world: World, device) -> torch.Tensor:
    """Eq. 6's weights of a run: those saved in the checkpoint it resumes, else counted."""
    if state is not None and "class_weights" in state:
        return state["class_weights"].to(device)
    labels = SemanticKittiSSC(cfg.dataset, cfg.train_sequences, depth_dir=None, images=False)
    return stage2_class_weights(cfg, labels, key, world).to(device)


# ----------------------------------------------------------------------------------------
def make_optimizer(net: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW over the trainable parameters of `net`, at `cfg`'s learning rate and weight decay."""
    return torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=cfg.lr,
                             weight_decay=cfg.weight_decay)


class TrainingDiverged(ValueError):
    """The loss or the gradient norm of a step is not finite: the step is not taken and
    nothing of it is written."""


def train(cfg: TrainConfig, resume: bool = False, stop_at: int | None = None, progress: bool = True,
          device: str | None = None, workers: int = 0, overwrite: bool = False) -> dict:
    """Train the model of `cfg.model`; return the last checkpoint's training state and "model", its state dict.

    Under torchrun every process calls this (see the module docstring); each returns its
    own replica's state, identical on every rank.

    Before any compute the output folder is checked: it must be writable, it is locked
    for this run (`files.FolderLock`: a second training into it stops at once), and it
    may hold another run only with `resume` (continue it) or `overwrite` (replace it).

    Args:
        cfg: the run's configuration (paths and sequence ids in any spelling: the run
            uses `canonical_config(cfg)`).
        resume: continue from `cfg.out/checkpoint.pt` (saved with the same config).
        stop_at: leave after this step with a checkpoint, as an interrupted run would
            (the schedule still runs to `cfg.steps`; resume to finish).
        progress: show progress bars (rank 0 only).
        device: "cpu", "cuda" or "cuda:N" for a single process; None: CUDA when
            available. Under torchrun: GPU LOCAL_RANK, or the CPU when CUDA is not
            available or `device` is "cpu".
        workers: DataLoader worker processes reading the stage-2 images (0: in this
            process); they change nothing in the result.
        overwrite: replace the run in `cfg.out` (its checkpoint.pt and model.pt are
            removed before the first step).

    Raises:
        ConfigError: a field of `cfg` the trainer refuses (`check_config`).
        TrainingDiverged: a step's loss or gradient norm is not finite.
        OSError: the output folder cannot be written or is in use by another training.
        ValueError: a run in `cfg.out` (neither `resume` nor `overwrite`), or a
            checkpoint to resume that does not match `cfg`.
    """
    check_config(cfg)
    if not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0, got {workers!r}")
    if resume and overwrite:
        raise ValueError("resume continues the run in the output folder, overwrite replaces it: not both")
    cfg = canonical_config(cfg)
    world = distributed.setup_world(device)
    lock = files.FolderLock(cfg.out, "training output folder") if world.main else None
    try:
        if lock is not None:
            lock.acquire()  # writable, and no other training writes there
        _check_out(Path(cfg.out), resume, overwrite, world)
        return _train(cfg, world, resume, stop_at, progress and world.main, workers)
    finally:
        if lock is not None:
            lock.release()
        if world.owns_group:
            tdist.destroy_process_group()


def _check_out(out: Path, resume: bool, overwrite: bool, world: World) -> None:
    """A run in `out` is continued (`resume`) or replaced (`overwrite`), never silently."""
    held = [name for name in ("checkpoint.pt", "model.pt") if (out / name).exists()]
    if resume:
        if not (out / "checkpoint.pt").is_file():
            raise FileNotFoundError(f"{out / 'checkpoint.pt'}: checkpoint not found (nothing to resume)")
        return
    if held and not overwrite:
        raise ValueError(f"{out}: holds a run ({', '.join(held)}); continue it with --resume, or replace it "
                         "with --overwrite")
    if held and world.main:
        for name in held:
            (out / name).unlink()
    distributed.barrier(world)


def _shared_m_out(stage1, cfg: TrainConfig, sequences, world: World, progress: bool) -> np.ndarray:
    """Stage 1's M_out of the labelled frames of `sequences`, packed (n, 32768) in
    `data.Stage2Frames`' order: each process computes every world-size-th frame, and the
    rows are summed over the processes, so that every one holds them all."""
    depth = SemanticKittiSSC(cfg.dataset, sequences, depth_dir=cfg.depth_dir, images=False, targets=False,
                             labelled=True)
    packed = packed_m_out(stage1, depth, range(world.rank, len(depth), world.size), progress)  # this rank's rows
    return distributed.sum_over_ranks(packed, world)


@dataclass
class _Run:
    """A training in progress: its model, optimiser, data and position."""

    cfg: TrainConfig
    world: World
    net: torch.nn.Module  # the model (`protocol.PipelineModel`)
    model: torch.nn.Module  # the same, wrapped in DistributedDataParallel under torchrun
    optimizer: torch.optim.Optimizer
    batches: object  # iterator over the training batches, from the current sample on
    val_set: object  # the validation frames, or None
    weights: torch.Tensor | None  # Eq. 6's class weights, for a class-weighted loss
    step: int = 0
    samples: int = 0  # position in the global sample order
    history: list = field(default_factory=list)

    def state(self) -> dict:
        """The training state a checkpoint stores beside the model (`resume` reads it)."""
        distributed.check_replicas(self.net, self.world)
        state = {"train_config": recorded_config(self.cfg), "optimizer": self.optimizer.state_dict(),
                 "rng": distributed.gather_rng(self.world), "world_size": self.world.size, "step": self.step,
                 "samples": self.samples, "history": self.history}
        if self.weights is not None:
            state["class_weights"] = self.weights.cpu()
        return state


def _setup(cfg: TrainConfig, world: World, resume: bool, progress: bool, workers: int) -> tuple[_Run, dict | None]:
    """The model (the same initialisation on every rank), its optimiser, the data and, with
    `resume`, the state of the checkpoint it continues (also returned)."""
    out, device = Path(cfg.out), world.device

    # 1. The model and its optimiser.
    torch.manual_seed(cfg.seed)
    try:
        net = build_model(cfg.model.kind, configured_model(cfg)).to(device)
    except (pickle.UnpicklingError, EOFError, RuntimeError, AttributeError, TypeError, ValueError) as exc:
        if cfg.model.pretrained is None:
            raise
        raise ConfigError("model.pretrained", f"TrainConfig.model.pretrained {cfg.model.pretrained}: not torchvision "
                                              f"ResNet-50 weights ({_first_line(exc)})") from None
    if world.rank > 0:  # rank 0 keeps a single process's stream; the others draw their own dropout
        torch.manual_seed(cfg.seed + 1_000_003 * world.rank)
    optimizer = make_optimizer(net, cfg)
    step, samples, history, state = 0, 0, [], None
    if resume:
        path = out / "checkpoint.pt"
        state = load_checkpoint(path)
        missing = [k for k in ("train_config", "optimizer", "step", "samples", "history", "rng") if k not in state]
        if missing:
            raise ValueError(f"{path}: a finished model or a foreign file without training state (no {missing}); "
                             "nothing to resume")
        saved = asdict(_saved_config(state, path))
        now = asdict(cfg)
        changed = sorted(k for k in saved if k != "out" and saved[k] != now[k])  # the folder may have moved
        if changed:
            raise ValueError(f"{path}: saved with a different config ({changed}); resume needs the same")
        try:
            net.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
        except (RuntimeError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: its weights or optimiser state do not fit this model ({_first_line(exc)})") \
                from None
        step, samples, history = state["step"], state["samples"], list(state["history"])

    # 2. The data, as the model reads it (`protocol`): M_in; or the images and M_out.
    m_out = cfg.model.m_out  # a folder of proposals, or a stage-1 checkpoint run here once per frame
    stage1 = None if m_out is None or Path(m_out).is_dir() else load_model(m_out, device, kind="occupancy")

    def frames(sequences, key):
        source = {}
        if stage1 is not None:
            source = {"m_out": _shared_m_out(stage1, cfg, sequences, world, progress)}
        elif m_out is not None:
            source = {"proposals_dir": m_out}
        return frames_for(net, cfg.dataset, sequences, keys=(key,), depth_dir=cfg.depth_dir, progress=progress,
                          **source)

    train_set = frames(cfg.train_sequences, net.target_key)
    val_set = frames(cfg.val_sequences, net.scored_against) if cfg.val_sequences else None
    net.prepare_training()
    weights = _class_weights(cfg, state, net.target_key, world, device) if net.class_weighted else None
    if len(train_set) == 0:
        raise ValueError(f"{cfg.dataset}: no labelled frames in sequences {cfg.train_sequences}")
    sampler = EpochSampler(len(train_set), cfg.seed, start=samples, rank=world.rank, world_size=world.size)
    loader = torch.utils.data.DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler,
                                         num_workers=workers, pin_memory=device.type == "cuda")
    batches = iter(loader)  # draws the loader's base seed from torch's generator: before the restore below
    if state is not None:
        distributed.restore_rng(state["rng"], world, cfg.seed, step)

    # 3. DistributedDataParallel averages the gradients of the ranks in backward.
    model = net
    if world.size > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    return _Run(cfg, world, net, model, optimizer, batches, val_set, weights, step, samples, history), state


def _step(run: _Run) -> None:
    """One optimiser step on the next batch, logged in `run.history`.

    Raises:
        TrainingDiverged: the loss or the gradient norm is not finite (the step is not taken).
    """
    cfg, net, device = run.cfg, run.net, run.world.device
    batch = next(run.batches)
    for group in run.optimizer.param_groups:
        group["lr"] = lr_at(run.step, cfg)
    target = batch[net.target_key].to(device, non_blocking=True)
    logits = run.model(*net.inputs_of(batch))
    parts = net.loss(logits, target, run.weights, cfg.model.pos_weight)
    run.optimizer.zero_grad(set_to_none=True)
    parts["loss"].backward()
    norm = float(torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip))  # the same on every rank
    logged = distributed.mean_over_ranks(torch.stack(list(parts.values())), run.world).tolist()  # all ranks' loss
    if not (math.isfinite(logged[0]) and math.isfinite(norm)):  # never a step on NaN: it would write NaN weights
        raise TrainingDiverged(f"step {run.step + 1}: the loss is {logged[0]:.4g} and the gradient norm {norm:.4g}; "
                               "training diverged and stops before the step")
    run.optimizer.step()
    run.step, run.samples = run.step + 1, run.samples + cfg.batch_size * run.world.size
    run.history.append({"step": run.step, **dict(zip(parts, logged))})


def _validate(run: _Run) -> str:
    """Score the model on the validation frames, log it in `run.history`; the line to print."""
    distributed.broadcast_buffers(run.net, run.world)
    scores = scalar_scores(evaluate(run.net, run.val_set, world=run.world), run.net.score_keys)
    run.history.append({"step": run.step, "val": scores})
    line = ", ".join(f"{r} m {100 * s['iou']:.2f}" for r, s in scores.items())
    if "miou" in run.net.score_keys:
        line += f"; mIoU {100 * scores['51.2']['miou']:.2f}"
    return f"step {run.step}: val IoU {line}"


def _train(cfg: TrainConfig, world: World, resume: bool, stop_at: int | None, progress: bool, workers: int) -> dict:
    out = Path(cfg.out)
    run, state = _setup(cfg, world, resume, progress, workers)
    saved = state["step"] if state is not None else None  # the step of the last checkpoint written
    run.model.train()
    with tqdm(total=cfg.steps, initial=run.step, desc=cfg.model.kind, unit="step", disable=not progress) as bar:
        t0, start = time.perf_counter(), run.step
        last = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
        payload = None
        while run.step < last:
            try:
                _step(run)
            except TrainingDiverged as exc:
                raise TrainingDiverged(f"{exc} (last checkpoint: {'none' if saved is None else f'step {saved}'}); "
                                       "lower the learning rate or check the data") from None
            bar.update(1)
            rate = cfg.batch_size * world.size * (run.step - start) / (time.perf_counter() - t0)
            bar.set_postfix(loss=f"{run.history[-1]['loss']:.4f}", samples_per_s=f"{rate:.2f}")
            if run.val_set is not None and (run.step % cfg.val_every == 0 or run.step == cfg.steps):
                line = _validate(run)
                if world.main:
                    bar.write(line)
            if run.step % cfg.checkpoint_every == 0 or run.step == last:
                payload = run.state()
                if world.main:
                    save_checkpoint(out / "checkpoint.pt", run.net, **payload)
                saved = run.step
                distributed.barrier(world)  # no rank goes on before the file is there
    final = payload if payload is not None and payload["step"] == run.step else run.state()
    if run.step == cfg.steps and world.main:  # the finished model, without optimiser state
        save_checkpoint(out / "model.pt", run.net, compact=True,
                        **{k: final[k] for k in ("train_config", "step", "history")})
    distributed.barrier(world)
    return {"model": run.net.state_dict(), **final}
