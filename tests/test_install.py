"""A wheel install works away from the repository: the package carries the bundled sample,
the real frame, the committed checkpoints, the ablation results and the compiled attention
core's source, and `voxformer-edu demo` runs from another folder."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_wheel_runs_the_demo_from_another_folder(tmp_path):
    wheels, site, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "elsewhere"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet"]
    subprocess.run([*pip, "wheel", str(REPO), "--no-deps", "--no-build-isolation", "-w", str(wheels)], check=True,
                   cwd=tmp_path)
    (wheel,) = wheels.glob("voxformer_edu-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], check=True, cwd=tmp_path)
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    env.pop("VOXFORMER_EDU_HOME", None)
    where = subprocess.run([sys.executable, "-c", "import voxformer_edu.resources as r; print(r.home())"], env=env,
                           cwd=work, capture_output=True, text=True, check=True)
    assert Path(where.stdout.strip()) == site / "voxformer_edu"  # the installed copy, not the repository
    assert (site / "voxformer_edu" / "results" / "ablations.json").is_file()  # what notebook 08 reads
    assert (site / "voxformer_edu" / "ops" / "csrc" / "deformable_core.cpp").is_file()  # the "compiled" attention core
    run = subprocess.run([sys.executable, "-m", "voxformer_edu", "demo", "--out", "out"], env=env, cwd=work,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (work / "out" / "demo.rrd").stat().st_size > 0 and "VoxFormer" in run.stdout
