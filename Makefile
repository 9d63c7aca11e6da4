# bodycap — set-up and main jobs.  `make demo` and `make test` each create .venv if missing
# and install the project (editable, with dev extras) before running.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
BROAD  ?= ../shared/data/broad

.PHONY: demo web test bench clean-venv

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml setup.py estimators/_kernel.c skeleton/_kinematics.c clients/python/pyproject.toml | $(PY)
	PYTHONWARNINGS=ignore $(PY) -m pip install -q --upgrade pip
	PYTHONWARNINGS=ignore $(PY) -m pip install -q -e '.[dev]'
	PYTHONWARNINGS=ignore $(PY) -m pip install -q -e clients/python
	touch $@

ARGS   ?=

demo: $(STAMP) web  # options for bodycap demo: make demo ARGS="--http 127.0.0.1:38000 --zenoh-listen tcp/127.0.0.1:7448"
	$(VENV)/bin/bodycap demo --broad $(BROAD) $(ARGS)

web:  # the web viewer (three.js from npm) into clients/web/dist, served by the API at /
	@if command -v npm >/dev/null 2>&1; then cd clients/web && { npm install --no-audit --no-fund --silent && node build.mjs \
	  || echo "make web: the viewer build failed (see above); the API still runs"; }; \
	else echo "make web: npm not found, web viewer not built (the API still runs)"; fi

test: $(STAMP) web  # web: the viewer's npm packages for the browser test (skipped, with the reason, without npm or chromium)
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) tests/bench/bench_filters.py

.PHONY: bench-gaitmap
GAITMAP_VENV ?= .venv-gaitmap
bench-gaitmap:  # gait events of bodycap and gaitmap side by side (docs/benchmarks.md); gaitmap in its own venv, not a bodycap dependency
	@test -f $(GAITMAP_VENV)/.installed-stamp || { $(PYTHON) -m venv $(GAITMAP_VENV) \
	  && PYTHONWARNINGS=ignore $(GAITMAP_VENV)/bin/python -m pip install -q --upgrade pip \
	  && PYTHONWARNINGS=ignore $(GAITMAP_VENV)/bin/python -m pip install -q . gaitmap==2.6.0 gaitmap-mad==2.6.0 \
	  && touch $(GAITMAP_VENV)/.installed-stamp; }
	$(GAITMAP_VENV)/bin/python tests/bench/bench_gait.py --events-only

.PHONY: reliability
reliability: $(STAMP)  # the whole reliability suite at full size (docs/reliability.md); `make test` runs its fast subset
	BODYCAP_RELIABILITY=full $(PY) -m pytest -q -s tests/reliability

.PHONY: soak
SOAK_S ?= 1800
soak: $(STAMP)  # 20 recording suits, API and 50 stream clients for SOAK_S seconds (docs/reliability.md); not in CI
	BODYCAP_SOAK_S=$(SOAK_S) $(PY) -m pytest -q -s tests/reliability/test_soak.py

clean-venv:
	rm -rf $(VENV)

# bodycap-c-node on zenoh-pico, built out of tree into clients/c/build/ (docs/nodes.md).
# zenoh-pico comes from ZENOH_PICO_DIR (a source tree) or else the release tarball below.
ZENOH_PICO_DIR     ?=
ZENOH_PICO_TARBALL ?= ../shared/vendor/zenoh-pico-1.9.0.tar.gz

.PHONY: c-node
c-node:
	ZENOH_PICO_DIR="$(ZENOH_PICO_DIR)" ZENOH_PICO_TARBALL="$(abspath $(ZENOH_PICO_TARBALL))" sh clients/c/build-node.sh
