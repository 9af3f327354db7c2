"""Write the student notebooks from the masters: solutions replaced by stubs, outputs cleared.

    python scripts/make_student.py [--src notebooks] [--out student]     (or: make student)

The master notebooks (notebooks/NN_*.ipynb) hold each exercise's solution between nbgrader's
markers, `### BEGIN SOLUTION` and `### END SOLUTION`, in a code cell that first sets the
answer to a stub value (`answer = None`, `explanation = ""`) and ends with its check
(`voxformer_edu.exercises`). nbgrader's own ClearSolutions preprocessor cuts each marked
region out and leaves the comment `# YOUR CODE HERE`, so the stub stays and the student
notebook runs top to bottom, each check printing "✗ Exercise N.k" until it is solved; its
ClearOutput preprocessor then empties every output. Only those two preprocessors are used,
not nbgrader's course database or its `generate_assignment` command: there is nothing to
grade or collect, just a notebook to hand out.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import nbformat
from nbgrader.preprocessors import ClearOutput, ClearSolutions

ROOT = Path(__file__).resolve().parent.parent
BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
STUB = "# YOUR CODE HERE"
EXERCISE = re.compile(r"exercises\.(?:check|explain)\(\s*\"(\d+\.\d+)\"")


def exercise_names(nb) -> list[str]:
    """The exercise numbers ("1.2") whose checks a notebook calls, in order."""
    return [m.group(1) for cell in nb.cells if cell.cell_type == "code" for m in EXERCISE.finditer(cell.source)]


def student_version(nb):
    """The student version of a master notebook (a new notebook; the master is not changed)."""
    nb = nbformat.from_dict(nb)  # a copy
    resources: dict = {}
    clear = ClearSolutions(code_stub={"python": STUB}, text_stub="YOUR ANSWER HERE", enforce_metadata=False)
    nb, resources = clear.preprocess(nb, resources)
    nb, resources = ClearOutput().preprocess(nb, resources)
    nb.metadata.pop("widgets", None)  # widget state of the master's last run
    for cell in nb.cells:
        if BEGIN in cell.source or END in cell.source:
            raise RuntimeError(f"a solution marker is left in a cell:\n{cell.source}")
    return nb


def make_student(src: Path, out: Path) -> list[Path]:
    """Write `out/NN_*.ipynb` for every `src/NN_*.ipynb` and return their paths.

    A notebook without exercises is written too, its outputs cleared.

    Raises:
        RuntimeError: an unbalanced solution marker, or a check without a marked solution.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    masters = sorted(src.glob("[0-9][0-9]_*.ipynb"))
    if not masters:
        raise RuntimeError(f"no notebooks NN_*.ipynb in {src}")
    for path in masters:
        master = nbformat.read(path, as_version=4)
        if exercise_names(master) and not any(BEGIN in c.source for c in master.cells):
            raise RuntimeError(f"{path.name} has exercise checks but no marked solution")
        target = out / path.name
        nbformat.write(student_version(master), target)
        written.append(target)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--src", type=Path, default=ROOT / "notebooks", help="folder of the master notebooks")
    parser.add_argument("--out", type=Path, default=ROOT / "student", help="folder to write the student notebooks to")
    args = parser.parse_args(argv)
    for path in make_student(args.src, args.out):
        names = exercise_names(nbformat.read(path, as_version=4))
        print(f"{path}: exercises {', '.join(names) if names else '(none)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
