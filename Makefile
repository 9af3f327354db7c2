# Quick start: `make demo` (the pipeline on the bundled sample) and `make test` (every test,
# notebooks included). Both create the local virtual environment .venv when it is missing.
#
# torch is installed first, from $(TORCH_SPEC), so that pip does not pull a CUDA build on a
# CPU machine. A GPU user passes the CUDA wheel instead, for example
#   make test TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu128"

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -e ".[notebooks,test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/voxformer-edu demo --out outputs

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile tests notebooks --nbval --nbval-sanitize-with notebooks/sanitize.cfg

clean:
	rm -rf $(VENV) outputs
