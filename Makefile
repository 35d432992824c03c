# Two commands do all the set-up on a fresh machine (only Python needed):
#   make demo   the runtime on a shipped flight log (edge install: no torch)
#   make test   the test suite (dev install: torch CPU, onnx, pytest, ruff)
PYTHON ?= python3
EDGE := .venv-edge
DEV := .venv
LOG ?= data/flights/horizontal/path_04.mcap
MODE ?= rda
# empty: the runtime's default (the displacement model); MODEL=distance: the paper's scalar path
MODEL ?=
# GNSS (the log's truth) for the first this many seconds, then dead reckoning: the epoch lines' source
# switches from gnss to dead_reckoning, and the summary says how the outage ended
GNSS_WINDOW ?= 20

.PHONY: demo test lint bench reproduce clean

$(EDGE)/.installed: pyproject.toml
	$(PYTHON) -m venv $(EDGE)
	$(EDGE)/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
	$(EDGE)/bin/python -m pip install -q --disable-pip-version-check -e .
	touch $@

$(DEV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(DEV)
	$(DEV)/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
	$(DEV)/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
	touch $@

demo: $(EDGE)/.installed
	$(EDGE)/bin/runtime --models models/ --mode $(MODE) --replay $(LOG) --gnss-window $(GNSS_WINDOW) $(if $(MODEL),--model $(MODEL))

test: $(DEV)/.installed
	$(DEV)/bin/ruff check .
	$(DEV)/bin/pytest -q

lint: $(DEV)/.installed
	$(DEV)/bin/ruff check .

bench: $(EDGE)/.installed $(DEV)/.installed
	$(DEV)/bin/runtime bench

reproduce: $(DEV)/.installed
	$(DEV)/bin/trainer reproduce

clean:
	rm -rf $(EDGE) $(DEV) .pytest_cache .ruff_cache
