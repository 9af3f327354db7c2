"""Where the bundled sample, the bundled real frame and the committed checkpoints are, however the package is installed.

In a git clone or an editable install they are the repository's `data_samples/` and
`checkpoints/`, beside the package; a wheel (`pip install .`) carries the same folders
inside the package, as `voxformer_edu/data_samples` and `voxformer_edu/checkpoints`
(pyproject.toml maps them there). `VOXFORMER_EDU_HOME`, when set, names a folder holding
both instead (a copy on a shared server, say). So the demo, the notebooks and the tests
find them from any working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["HOME_VARIABLE", "home", "sample_root", "real_root", "checkpoint_path"]

HOME_VARIABLE = "VOXFORMER_EDU_HOME"  # a folder holding data_samples/ and checkpoints/
_PACKAGE = Path(__file__).resolve().parent


def home() -> Path:
    """The folder holding `data_samples/` and `checkpoints/`.

    Raises:
        FileNotFoundError: none of the places above holds them (the message names each).
    """
    places = [Path(os.environ[HOME_VARIABLE])] if os.environ.get(HOME_VARIABLE) else []
    places += [_PACKAGE.parent, _PACKAGE]  # a clone or an editable install; a wheel
    for place in places:
        if (place / "data_samples" / "sequences").is_dir() and (place / "checkpoints").is_dir():
            return place
    raise FileNotFoundError(
        "the bundled sample and checkpoints are not installed: looked for data_samples/ and checkpoints/ in "
        + ", ".join(str(p) for p in places) + f"; set {HOME_VARIABLE} to a folder holding both (a copy of the "
        "repository's) or pass the paths explicitly"
    )


def sample_root() -> Path:
    """The bundled sample's SemanticKITTI root (it holds `sequences/00/`)."""
    return home() / "data_samples"


def real_root() -> Path:
    """The bundled real KITTI frame's SemanticKITTI root, `data_samples/real_kitti` (it holds
    `sequences/00/` with frame 000000: stereo pair, scan, point labels, v1.0 voxel files; see
    its README for the source and licences).

    Raises:
        FileNotFoundError: the folder is not installed (the message names where it looked).
    """
    root = sample_root() / "real_kitti"
    if not (root / "sequences").is_dir():
        raise FileNotFoundError(f"{root}: the bundled real KITTI frame is not installed (no sequences/ folder)")
    return root


def checkpoint_path(name: str) -> Path:
    """`checkpoints/NAME/model.pt` of a committed model, NAME a folder of `checkpoints/` (e.g. "stage1_tiny",
    "voxformer_s_small", "lmscnet_paper"; docs/research.md lists them all)."""
    return home() / "checkpoints" / name / "model.pt"
