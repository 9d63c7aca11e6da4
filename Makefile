# bodycap — set-up and main jobs.  `make demo` and `make test` each create .venv if missing
# and install the project (editable, with dev extras) before running.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
BROAD  ?= ../shared/data/broad

.PHONY: demo test bench clean-venv

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml clients/python/pyproject.toml | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -m pip install -q -e clients/python
	touch $@

demo: $(STAMP)
	$(VENV)/bin/bodycap demo --broad $(BROAD)

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) tests/bench/bench_filters.py

clean-venv:
	rm -rf $(VENV)
