# multiflex — the two commands the README promises: `make test` and `make demo`.
# Both create .venv from pyproject.toml when it is missing or older than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: venv test test-fast lint demo bench campaign clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(PY) -m ruff check multiflex_core services controller_emu deploy tests
	$(PY) -m mypy
	$(PY) -m pytest -q tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -x -m "not slow and not integration and not soak" tests

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy

demo: $(STAMP)
	$(PY) -m services.cli demo deploy/cells/deburr.toml deploy/jobs/deburr_6.toml

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[dev,bench]'
	$(PY) -m services.cli bench motion
	$(PY) -m services.cli bench deburr --seeds 20

campaign: $(STAMP)
	$(PY) -m pytest -q -s -m campaign tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
