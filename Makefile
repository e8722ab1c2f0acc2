# Set-up and entry points. `make demo` and `make test` do everything on a fresh machine:
# create the virtualenv, install torch (unless the interpreter already has one) and the package,
# then run. Override TORCH_SPEC for another torch build, e.g. TORCH_SPEC='torch==2.13.0'.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test info clean

$(BIN)/python:
	$(PYTHON) -m venv --system-site-packages $(VENV)

$(STAMP): pyproject.toml setup.py | $(BIN)/python
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q "setuptools>=64" wheel
	$(BIN)/python -m pip install -q --no-build-isolation -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/depthformer demo --out demo_out

test: install
	$(BIN)/python -m pytest -q

info: install
	$(BIN)/depthformer info

clean:
	rm -rf $(VENV) build *.egg-info demo_out
