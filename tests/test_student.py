"""`make student`: the student notebooks are generated from the masters, run top to bottom and
report every exercise as not solved yet.

Each student notebook executes like its master (about the masters' time in all, a few minutes on
one core); the tests of this file share one module-scoped generation and, under
`pytest -n 2 --dist loadfile`, run one after the other in one worker.
"""

import importlib.util
import os
import re
from pathlib import Path

import nbformat
import pytest

pytest.importorskip("nbgrader")
from nbclient import NotebookClient  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MASTERS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
TAUGHT = [p for p in MASTERS if p.name[:2] <= "07"]  # 00..07 carry exercises


def _make_student():
    spec = importlib.util.spec_from_file_location("make_student", ROOT / "scripts" / "make_student.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_student = _make_student()


@pytest.fixture(scope="module")
def student_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("student")
    written = make_student.make_student(ROOT / "notebooks", out)
    assert [p.name for p in written] == [p.name for p in MASTERS]
    return out


def test_student_notebooks_have_stubs_and_no_solutions_or_outputs(student_dir):
    for master in TAUGHT:
        nb = nbformat.read(student_dir / master.name, as_version=4)
        sources = "\n".join(c.source for c in nb.cells)
        assert "BEGIN SOLUTION" not in sources and "END SOLUTION" not in sources
        assert sources.count(make_student.STUB) >= len(make_student.exercise_names(nb)), master.name
        assert all(not c.get("outputs") and c.get("execution_count") is None for c in nb.cells if c.cell_type == "code")
        n = int(master.name[:2])
        names = make_student.exercise_names(nb)
        assert 3 <= len(names) <= 5 and all(name.startswith(f"{n}.") for name in names), names


@pytest.mark.parametrize("name", [p.name for p in TAUGHT])
def test_student_notebook_runs_and_reports_every_exercise_unsolved(student_dir, name):
    nb = nbformat.read(student_dir / name, as_version=4)
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(student_dir)}}).execute()
    finally:
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS")
        else:
            os.environ["OMP_NUM_THREADS"] = env_threads
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                   if o.get("output_type") == "stream")
    assert "✓" not in text, "a student notebook reports an exercise as solved"
    for exercise in make_student.exercise_names(nb):
        assert re.search(rf"^✗ Exercise {re.escape(exercise)}\b", text, re.M), f"{name}: no ✗ line for {exercise}"
