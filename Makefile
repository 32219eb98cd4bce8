# The README's two commands: `make demo` (the main job) and `make test`.
# Both create .venv at the repository root when it is missing and install the stack.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench reproduce clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m tuner evaluate

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(PY) -m ruff check prosthesis_core tuner

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) bags/demo
