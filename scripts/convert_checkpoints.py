"""Convert checkpoints of the first format to the one that names its model (`checkpoint.FORMAT`).

    python scripts/convert_checkpoints.py checkpoints/*/model.pt [--out-dir DIR]

A first-format file stores the trainer's settings ("config": stage, semantic, temporal and a
preset *name*) and rebuilds the model from that name. The converted file stores what the
preset gave at the time, the model's own config, under "kind" and "model_config"; the
weights, step and history are carried over unchanged, and the settings become
"train_config" with "model" in place of stage/semantic/temporal. A file is rewritten in
place unless --out-dir is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from voxformer_edu.checkpoint import MODELS, build_model, model_config, save_checkpoint


def kind_of_settings(config: dict) -> str:
    """The model a first-format file's settings describe."""
    if config.get("stage", 1) == 1:
        return "lmscnet" if config.get("semantic", False) else "occupancy"
    return "voxformer-t" if config.get("temporal", False) else "voxformer-s"


def convert(state: dict) -> tuple[torch.nn.Module, dict]:
    """The model (with the file's weights) and the rest of a first-format checkpoint's state."""
    if "config" not in state or "kind" in state:
        raise ValueError("not a first-format checkpoint (no 'config', or it names its model already)")
    settings = dict(state["config"])
    kind = kind_of_settings(settings)
    model = build_model(kind, model_config(kind, settings.get("preset", "tiny")))
    model.load_state_dict(state["model"])
    train_config = {k: v for k, v in settings.items() if k not in ("stage", "semantic", "temporal")}
    train_config["model"] = kind
    rest = {k: v for k, v in state.items() if k not in ("config", "model")}
    return model, {"train_config": train_config, **rest}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", help="first-format checkpoint files")
    parser.add_argument("--out-dir", default=None, help="write the converted files here (default: in place)")
    args = parser.parse_args()
    for path in map(Path, args.paths):
        model, state = convert(torch.load(path, map_location="cpu", weights_only=True))
        out = path if args.out_dir is None else Path(args.out_dir) / path.name
        save_checkpoint(out, model, **state)
        print(f"{path} -> {out}: {state['train_config']['model']} ({MODELS[state['train_config']['model']].description})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
