# Quick start: `make demo` (the pipeline on the bundled sample), `make lab` (the student notebooks in
# JupyterLab; `make lab-master` the masters, solutions included) and `make test` (every test,
# notebooks included).
# Each creates the local virtual environment .venv when it is missing. Without make (Windows,
# or any machine): the README's "Install without make" gives the same steps by hand.
#
# torch is installed first, alone, from $(TORCH_SPEC): PyTorch's CPU index by default, so that pip
# does not pull the multi-GB CUDA build on a laptop (Linux, Windows and macOS alike); its own
# dependencies come with the rest from the ordinary index. A GPU user passes
# the CUDA wheel instead, for example
#   make test TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
# Every other package comes at the exact version of requirements/lock.txt, the tested
# environment (`make lock` writes it anew from pyproject.toml; README, "The locked environment").

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
LOCK ?= requirements/lock.txt
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The oldest Python the package supports (pyproject.toml's requires-python).
CHECK_PYTHON := import sys; v = sys.version_info; sys.exit(0 if v >= (3, 11) else \
	f"{sys.executable} is Python {v.major}.{v.minor}; voxformer_edu needs Python 3.11 or newer: \
run make with PYTHON=python3.11 (or any python >= 3.11) after removing $(VENV)")

.PHONY: demo test test-portable test-browser lab lab-master student install lock clean

install: $(STAMP)

# A .venv left by a failed or too-old set-up is never reused: its Python is checked first, and
# the stamp is written only after every install step has succeeded.
$(STAMP): pyproject.toml $(LOCK)
	@$(PYTHON) -c '$(CHECK_PYTHON)'
	@if [ -x $(BIN)/python ] && ! $(BIN)/python -c '$(CHECK_PYTHON)'; then exit 1; fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --no-deps $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -c $(LOCK) -e ".[notebooks,test,browser]"
	touch $(STAMP)

# The lock: every package of pyproject.toml's dependencies and extras, resolved afresh in a clean
# venv and frozen at its exact version (torch without its local build tag, so that the CPU and
# the CUDA wheel of the same release both satisfy it). Run it to move the class to newer
# releases, then `make test` and commit the new lock with the notebooks' outputs.
lock:
	@$(PYTHON) -c '$(CHECK_PYTHON)'
	rm -rf $(VENV)-lock
	$(PYTHON) -m venv $(VENV)-lock
	$(VENV)-lock/bin/python -m pip install --quiet --no-deps $(TORCH_SPEC)
	$(VENV)-lock/bin/python -m pip install --quiet -e ".[notebooks,test,browser]"
	mkdir -p $(dir $(LOCK))
	{ echo "# The tested environment: every package at its exact version, written by 'make lock' from"; \
	  echo "# pyproject.toml in a clean venv (Python $$($(VENV)-lock/bin/python -c 'import platform; print(platform.python_version())'))."; \
	  echo "# Used as pip constraints: pip install -c requirements/lock.txt -e \".[notebooks,test]\""; \
	  $(VENV)-lock/bin/python -m pip freeze --all --exclude-editable | grep -v '^pip==' | sed -E 's/^(torch==[^+]*)[+].*/\1/'; \
	} > $(LOCK)
	rm -rf $(VENV)-lock

demo: $(STAMP)
	$(BIN)/voxformer-edu demo --out outputs

# What a student opens: student/ (written first when it is missing; `make student` writes it afresh).
lab: $(STAMP)
	test -d student || $(BIN)/python scripts/make_student.py --src notebooks --out student
	$(BIN)/jupyter lab student

# The masters, solutions and outputs included (what a teacher edits; `make test` checks them).
lab-master: $(STAMP)
	$(BIN)/jupyter lab notebooks

# The student notebooks: student/NN_*.ipynb, the masters with every exercise's solution replaced by a stub and
# all outputs cleared (scripts/make_student.py, nbformat only). Generated, not committed; overwrites student/.
student: $(STAMP)
	$(BIN)/python scripts/make_student.py --src notebooks --out student

# One file per worker at a time, in collection order (--no-loadscope-reorder): xdist would otherwise run the files with
# the most tests first, so the two checkpoint reproductions (one test each, several minutes) would start last and
# end the run alone; in alphabetical order they start early and the other files fill the other worker around them.
PYTEST := $(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder -rs

test: $(STAMP)
	$(PYTEST) -m "not browser" tests notebooks --nbval --nbval-sanitize-with notebooks/sanitize.cfg

# A student's path in a real browser: JupyterLab on localhost, a student notebook run in headless Chromium
# (the system's: CHROMIUM, or chromium on the PATH; Debian: apt-get install chromium), its ✗ lines, one typed
# solution turning ✓, the 3D viewer drawn in the cell. Without Chromium the test is skipped and says why (-rs).
test-browser: $(STAMP)
	$(BIN)/python -m pytest -rs -m browser tests/test_browser.py

# "Another CPU" on this one: the notebooks and the repeatability tests again, with numpy's and
# torch's dispatched SIMD kernels forced onto their baseline paths (numpy.show_runtime() and
# torch.backends.cpu.get_cpu_capability() show it). What passes here holds up to rounding.
PORTABLE_ENV := NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR" ATEN_CPU_CAPABILITY=default
test-portable: $(STAMP)
	$(PORTABLE_ENV) $(BIN)/python -c 'import numpy, torch; numpy.show_runtime(); print("torch:", torch.backends.cpu.get_cpu_capability())'
	$(PORTABLE_ENV) $(PYTEST) -m repeatability tests
	$(PORTABLE_ENV) $(PYTEST) notebooks --nbval --nbval-sanitize-with notebooks/sanitize.cfg

clean:
	rm -rf $(VENV) outputs student
