# Quick start: `make demo` (the pipeline on the bundled sample), `make lab` (the notebooks in
# JupyterLab) and `make test` (every test, notebooks included, about 10 minutes on 2 cores).
# Each creates the local virtual environment .venv when it is missing. Without make (Windows,
# or any machine): the README's "Install without make" gives the same steps by hand.
#
# torch is installed first, from $(TORCH_SPEC), so that pip does not pull a CUDA build on a
# CPU machine. A GPU user passes the CUDA wheel instead, for example
#   make test TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu128"
# and a CPU desktop without the wheel on disk the CPU index:
#   make test TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The oldest Python the package supports (pyproject.toml's requires-python).
CHECK_PYTHON := import sys; v = sys.version_info; sys.exit(0 if v >= (3, 10) else \
	f"{sys.executable} is Python {v.major}.{v.minor}; voxformer_edu needs Python 3.10 or newer: \
run make with PYTHON=python3.11 (or any python >= 3.10) after removing $(VENV)")

.PHONY: demo test lab student install clean

install: $(STAMP)

# A .venv left by a failed or too-old set-up is never reused: its Python is checked first, and
# the stamp is written only after every install step has succeeded.
$(STAMP): pyproject.toml
	@$(PYTHON) -c '$(CHECK_PYTHON)'
	@if [ -x $(BIN)/python ] && ! $(BIN)/python -c '$(CHECK_PYTHON)'; then exit 1; fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -e ".[notebooks,test,teaching]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/voxformer-edu demo --out outputs

lab: $(STAMP)
	$(BIN)/jupyter lab notebooks

# The student notebooks: student/NN_*.ipynb, the masters with every exercise's solution replaced by a stub and
# all outputs cleared (nbgrader's ClearSolutions and ClearOutput; see scripts/make_student.py). Generated, not committed.
student: $(STAMP)
	$(BIN)/python scripts/make_student.py --src notebooks --out student

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile tests notebooks --nbval --nbval-sanitize-with notebooks/sanitize.cfg

clean:
	rm -rf $(VENV) outputs student
