"""The pipeline's four models as a table, and checkpoint files that name their model.

The models (`MODELS`, paper §3.3, §3.4 and the LMSCNet* baseline of Table 1):

    kind          network                     config                    reads              predicts
    occupancy     occupancy.OccupancyNet      occupancy.OccupancyConfig M_in               M_out, 2 logits (stage 1, Θ_occ)
    lmscnet       occupancy.LMSCNet           occupancy.LMSCNetConfig   M_in               20 classes (LMSCNet*)
    voxformer-s   model.VoxFormer             model.VoxFormerConfig     image + M_out      20 classes (stage 2, one frame)
    voxformer-t   model.VoxFormer             model.VoxFormerConfig     images + M_out     20 classes (stage 2, current
                                                                                           + 4 earlier frames)

Each network says what it reads, its loss and its prediction (`protocol.PipelineModel`);
this table is the one place that knows which network and config a kind names, and
VoxFormer's two kinds differ in their frames (`VoxFormerConfig.frame_offsets`).

A checkpoint is a dict of tensors and plain values only, so it loads with
`torch.load(path, weights_only=True)`. It names its model, as nanoGPT's `model_args` do::

    {"format": 2,
     "kind": "voxformer-s",                       # a key of MODELS
     "model_config": {...},                       # the model's own config (OccupancyConfig or VoxFormerConfig) as a dict
     "model": state_dict,
     ...}                                         # training state: "train_config", "optimizer", "rng", "step", ...

so `load_model(path)` rebuilds any of the four from the file alone, without the trainer.
Files of the first format (a "config" holding the trainer's settings and a preset name)
are refused with the command that converts them (`scripts/convert_checkpoints.py`).
"""

from __future__ import annotations

import dataclasses
import os
import typing
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from voxformer_edu import files
from voxformer_edu.distributed import warm_up_mkl
from voxformer_edu.model import OFFSETS_S, OFFSETS_T, VoxFormer, VoxFormerConfig
from voxformer_edu.occupancy import LMSCNet, LMSCNetConfig, OccupancyConfig, OccupancyNet

__all__ = [
    "Model", "MODELS", "SEMANTIC", "FORMAT", "model_config", "build_model", "kind_of", "config_to_dict",
    "config_from_dict", "FLOAT16_WEIGHTS", "save_checkpoint", "load_checkpoint", "model_from_checkpoint", "load_model",
    "check_kind", "portable_path", "resolve_recorded_path", "m_out_source", "load_semantic",
]

FORMAT = 2  # the checkpoint layout written here (format 1, the trainer's settings alone, is refused: see above)
# What a compact file (the trainer's model.pt) stores in float16: VoxFormer's query table Q, one
# row of d per query voxel, 8.4 M of the small preset's 8.6 M numbers (`queries.VoxelQueries`).
# Loading casts it back to float32 (`load_state_dict` copies into the float32 parameter).
FLOAT16_WEIGHTS = ("queries.table",)


@dataclass(frozen=True)
class Model:
    """One row of the table of models."""

    kind: str  # the name a checkpoint stores
    semantic: bool  # predicts the 20 classes (scored like the benchmark) rather than occupancy
    network: type  # the nn.Module class (a `protocol.PipelineModel`)
    config: type  # its config dataclass
    frame_offsets: tuple[int, ...] | None  # VoxFormer: the frames it reads (`VoxFormerConfig.frame_offsets`)
    description: str


MODELS = {m.kind: m for m in (
    Model("occupancy", False, OccupancyNet, OccupancyConfig, None, "stage 1, Θ_occ: M_in -> M_out (occupancy)"),
    Model("lmscnet", True, LMSCNet, LMSCNetConfig, None, "LMSCNet*: Θ_occ with a 20-class head, M_in -> classes"),
    Model("voxformer-s", True, VoxFormer, VoxFormerConfig, OFFSETS_S, "VoxFormer-S: current image + M_out -> classes"),
    Model("voxformer-t", True, VoxFormer, VoxFormerConfig, OFFSETS_T,
          "VoxFormer-T: current + 4 earlier images + M_out -> classes"),
)}
SEMANTIC = tuple(kind for kind, m in MODELS.items() if m.semantic)  # the kinds scored like the benchmark


def _row(kind: str) -> Model:
    if not isinstance(kind, str) or kind not in MODELS:
        raise ValueError(f"unknown model {kind!r}, expected one of {list(MODELS)}")
    return MODELS[kind]


def _first_line(exc: BaseException) -> str:
    """An exception as one short line: its type and the first line of its message."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__


def model_config(kind: str, preset: str, pretrained: str | None = None):
    """The config of model `kind` at `preset`, a classmethod of its config ("tiny", "paper", ...).

    Args:
        kind: a key of `MODELS`.
        preset: the name of a preset classmethod of the model's config class.
        pretrained: VoxFormer's paper preset only: local torchvision ResNet-50 weights for its backbone.
    """
    row = _row(kind)
    make = getattr(row.config, preset, None)
    presets = [n for n, v in vars(row.config).items() if isinstance(v, classmethod)]
    presets += [n for base in row.config.__mro__[1:] for n, v in vars(base).items()
                if isinstance(v, classmethod) and n not in presets]
    if make is None or preset not in presets:
        raise ValueError(f"{row.config.__name__} has no preset {preset!r}, expected one of {presets}")
    if pretrained is not None and row.frame_offsets is None:
        raise ValueError(f"model {kind!r}: pretrained weights are for VoxFormer's ResNet-50")
    if pretrained is not None and preset != "paper":
        raise ValueError("pretrained: only the paper preset's ResNet-50 loads torchvision weights")
    config = make(pretrained=pretrained) if pretrained is not None else make()
    return config if row.frame_offsets is None else replace(config, frame_offsets=row.frame_offsets)


def kind_of(config) -> str:
    """The kind of model a config builds: the row whose config class it is (and, for
    VoxFormer, whose frames it reads: one for VoxFormer-S, several for VoxFormer-T)."""
    for kind, row in MODELS.items():
        if type(config) is row.config and (row.frame_offsets is None or (config.n_frames > 1) == (len(row.frame_offsets) > 1)):
            return kind
    raise ValueError(f"not a model config: {type(config).__name__}")


def build_model(kind: str, config) -> nn.Module:
    """A freshly initialised model of `kind` from its config (checked against the kind)."""
    row = _row(kind)
    if kind_of(config) != kind:
        raise ValueError(f"model {kind!r}: the config describes a {kind_of(config)!r} model")
    return row.network(config)


def check_kind(model: nn.Module, kinds, name: str) -> None:
    """Refuse a model of another kind than `kinds` (a key of `MODELS`, or several) for the
    argument `name`, with a message that says what it is and what is needed."""
    wanted = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    if getattr(model, "kind", None) not in wanted:
        what = MODELS[model.kind].description if getattr(model, "kind", None) in MODELS else type(model).__name__
        raise ValueError(f"{name}: needs {' or '.join(repr(k) for k in wanted)}, got {what}")


# ----------------------------------------------------------------------------------------
# Configs as plain dicts


def config_to_dict(config) -> dict:
    """A config dataclass as a dict of plain values (nested configs as dicts), for a checkpoint."""
    return dataclasses.asdict(config)


def config_from_dict(cls, values: dict, source: str = "config"):
    """The inverse of `config_to_dict`: nested configs rebuilt, lists back to tuples.

    Fields missing from `values` take their defaults; a field the class does not have is
    an error that names it.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{source}: {cls.__name__} has no field(s) {unknown}")
    kwargs = {}
    for name, value in values.items():
        if dataclasses.is_dataclass(hints[name]):
            value = config_from_dict(hints[name], value, source)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


# ----------------------------------------------------------------------------------------
# Files


def save_checkpoint(path, model: nn.Module, compact: bool = False, **state) -> None:
    """Write `model` (with its kind and config) and any training `state` to `path`,
    atomically (`files.atomic_write`: never a half-written file).

    Args:
        path: the file to write (its folder is created).
        model: one of `MODELS`' networks (not wrapped in DistributedDataParallel).
        compact: store the weights named in `FLOAT16_WEIGHTS` in float16 (listed under
            "float16" in the file): half the size of a small-preset VoxFormer, for files
            that are read, not resumed (the trainer's model.pt; its checkpoint.pt stays
            float32 so that a resumed run continues exactly).
        state: further plain values and tensors to store ("step", "optimizer", ...).

    Raises:
        ValueError: `compact` and a weight in `FLOAT16_WEIGHTS` beyond float16's range.
    """
    config = model.config
    if getattr(config, "backbone", None) is not None and config.backbone.pretrained is not None:
        config = replace(config, backbone=replace(config.backbone, pretrained=None))  # the weights are in the file
    weights = model.state_dict()
    if compact:
        halved = [name for name in FLOAT16_WEIGHTS if name in weights]
        for name in halved:
            if weights[name].abs().max() > torch.finfo(torch.float16).max:
                raise ValueError(f"{path}: {name} holds values beyond float16's range; save it without compact")
            weights[name] = weights[name].half()
        state = {**state, "float16": halved}
    payload = {"format": FORMAT, "kind": model.kind, "model_config": config_to_dict(config),
               "model": weights, **state}
    files.atomic_write(path, lambda tmp: torch.save(payload, tmp))


def load_checkpoint(path) -> dict:
    """Read a checkpoint (tensors and plain values only) and check that it names its model.

    Raises:
        FileNotFoundError: no file at `path`.
        ValueError: not a readable checkpoint, or one of the first format (the message
            says how to convert it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (0 bytes), not a voxformer_edu checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which
        raise ValueError(f"{path}: not a readable voxformer_edu checkpoint ({_first_line(exc)})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a voxformer_edu checkpoint (a {type(state).__name__}, not a dict)")
    if "kind" not in state and "config" in state:
        raise ValueError(f"{path}: a checkpoint of the first format, which does not name its model; convert it "
                         f"with `python scripts/convert_checkpoints.py {path}`")
    missing = [k for k in ("kind", "model_config", "model") if k not in state]
    if missing:
        raise ValueError(f"{path}: not a voxformer_edu checkpoint (no {missing}; a bare state_dict?)")
    _row(state["kind"])  # a kind this version knows
    return state


def model_from_checkpoint(state: dict, device=None, source: str = "checkpoint") -> nn.Module:
    """The trained model of a loaded checkpoint, on `device` (default the CPU) in eval mode.

    Raises:
        ValueError: a config that builds no model, weights that do not fit it, or weights
            that are not finite (a diverged training); the message names `source`.
    """
    warm_up_mkl()  # the model's first sqrt, exp, ... on several threads would be a race (`distributed`)
    kind = state["kind"]
    if not isinstance(state["model_config"], dict):
        raise ValueError(f"{source}: model_config is a {type(state['model_config']).__name__}, not a dict")
    try:
        config = config_from_dict(_row(kind).config, state["model_config"], f"{source}: model_config")
        model = build_model(kind, config)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    except (TypeError, KeyError, AttributeError, RuntimeError) as exc:  # a field of the wrong type, say
        raise ValueError(f"{source}: its model_config builds no {kind} model ({_first_line(exc)})") from None
    weights = state["model"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise ValueError(f"{source}: its \"model\" is not a state dict of tensors")
    bad = [name for name, v in weights.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{source}: {len(bad)} weight tensor(s) hold NaN or inf ({', '.join(bad[:3])}): "
                         "the training that wrote it diverged")
    try:
        model.load_state_dict(weights)
    except (RuntimeError, TypeError, KeyError) as exc:
        raise ValueError(f"{source}: the weights do not fit the {kind} model its config describes "
                         f"({_first_line(exc)}...)") from None
    return model.to(device or "cpu").eval()


# ----------------------------------------------------------------------------------------
# Paths recorded in a checkpoint (the training's stage-1 checkpoint and proposals)


def portable_path(path, folder) -> str:
    """How a checkpoint in `folder` records the file or folder `path` it depends on (the
    stage-1 checkpoint of a VoxFormer training, say), so that it is found from any
    working directory.

    Relative to `folder` when `path` lies inside the folder above it (a sibling run, as in
    checkpoints/stage1_tiny beside checkpoints/voxformer_s_tiny, or inside the run
    itself): a folder of runs keeps working when it is moved or copied as a whole.
    Absolute otherwise: a run whose dependency lies elsewhere keeps working when the run
    alone is moved. `resolve_recorded_path` reads both.
    """
    path, folder = Path(path).resolve(), Path(folder).resolve()
    if path.is_relative_to(folder.parent) and folder.parent != Path(folder.anchor):
        return Path(os.path.relpath(path, folder)).as_posix()
    return str(path)


def resolve_recorded_path(value, checkpoint_path) -> Path | None:
    """A path recorded by `portable_path` in the checkpoint at `checkpoint_path`: absolute as
    it is, relative against the checkpoint's folder. A file written before paths were
    recorded so kept the path relative to the working directory of its training; such a
    path is used when it is found there and not beside the checkpoint (with a warning)."""
    if value is None:
        return None
    recorded = Path(value)
    if recorded.is_absolute():
        return recorded
    beside = Path(checkpoint_path).parent / recorded
    if not beside.exists() and recorded.exists():
        warnings.warn(f"{checkpoint_path}: the path {value} it records is not there relative to the checkpoint; "
                      "using it relative to the working directory (a checkpoint of an earlier version)", stacklevel=2)
        return recorded
    return beside


def load_model(path, device=None, kind: str | tuple[str, ...] | None = None) -> nn.Module:
    """Any committed or trained model rebuilt from its file alone, in eval mode.

    Args:
        path: a checkpoint written by the trainer (model.pt or checkpoint.pt).
        device: where the model goes (default the CPU).
        kind: refuse a checkpoint of another kind (a key of `MODELS`, or several).

    Returns:
        `occupancy.OccupancyNet` (occupancy), `occupancy.LMSCNet` (lmscnet) or `model.VoxFormer`
        (voxformer-s/-t).
    """
    state = load_checkpoint(path)
    if kind is not None:
        wanted = (kind,) if isinstance(kind, str) else tuple(kind)
        if state["kind"] not in wanted:
            raise ValueError(f"{path}: a {state['kind']!r} checkpoint ({MODELS[state['kind']].description}); "
                             f"expected {' or '.join(repr(k) for k in wanted)}")
    return model_from_checkpoint(state, device, str(path))


def m_out_source(model: nn.Module, state: dict, path, stage1_checkpoint=None, proposals_dir=None,
                 device=None) -> dict:
    """Where the trained `model` of the checkpoint `state` (read from `path`) gets its M_out,
    as `data.frames_for`'s keywords: {} for a model that reads M_in alone (LMSCNet*);
    else {"stage1": the occupancy network or None, "proposals_dir": a folder or None} from
    the ones given, or from what it was trained with (its training config's M_out source, a
    stage-1 checkpoint or a folder of proposals; a relative path there is relative to the
    checkpoint's folder, `resolve_recorded_path`).

    Raises:
        ValueError: a source given to a model that reads M_in; both given; neither given nor recorded.
        FileNotFoundError: the recorded stage-1 checkpoint is not there.
    """
    if "m_out" not in model.reads:
        if stage1_checkpoint is not None or proposals_dir is not None:
            raise ValueError(f"{path}: the {model.kind} model reads the depth maps, not M_out")
        return {}
    if stage1_checkpoint is not None and proposals_dir is not None:
        raise ValueError(f"{path}: pass one source of M_out, stage1_checkpoint or proposals_dir, not both")
    if stage1_checkpoint is None and proposals_dir is None:
        trained = state.get("train_config", {})
        section = trained.get("model")
        recorded = (section.get("m_out") if isinstance(section, dict)  # else the first, flat layout
                    else trained.get("stage1_checkpoint") or trained.get("proposals_dir"))
        source = resolve_recorded_path(recorded, path)
        if source is None:
            raise ValueError(f"{path}: says nothing of its M_out source; pass the stage-1 checkpoint")
        if not source.exists():
            raise FileNotFoundError(f"{path}: the M_out source it was trained with, {source}, is not there; pass "
                                    "--stage1-checkpoint (or --proposals)")
        stage1_checkpoint, proposals_dir = (None, source) if source.is_dir() else (source, None)
    stage1 = None if stage1_checkpoint is None else load_model(stage1_checkpoint, device, kind="occupancy")
    return {"stage1": stage1, "proposals_dir": proposals_dir}


def load_semantic(path, stage1_checkpoint=None, proposals_dir=None, device=None,
                  instead: str = "") -> tuple[nn.Module, dict]:
    """A trained semantic model (VoxFormer-S/T or LMSCNet*) from its checkpoint at `path`, on
    `device` in eval mode, and where it gets its M_out as `data.frames_for`'s keywords
    (`m_out_source`, from the sources given or the one it was trained with).

    Raises:
        ValueError: the checkpoint holds an occupancy network (the message names `path`,
            then `instead`: what to use for one), or one of `m_out_source`'s.
    """
    state = load_checkpoint(path)
    model = model_from_checkpoint(state, device, str(path))
    check_kind(model, SEMANTIC, f"{path}{instead}")
    return model, m_out_source(model, state, path, stage1_checkpoint, proposals_dir, device)
