# Two commands on a fresh machine: `make verify` and `make test`.
# Each builds .venv when it is missing or pyproject.toml changed (stamp file).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
NUMBA_CACHE_DIR ?= $(CURDIR)/.numba_cache
export NUMBA_CACHE_DIR

.PHONY: verify test bench lint venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# The full set writes reports/ and then asserts the default-resolution tolerances (pytest -m
# slow, reusing the cached runs). QUICK=1: the coarse rung of the cases with [compare] quick = true.
verify: $(STAMP)
	$(PY) -m verification verify $(if $(QUICK),--quick,)
	$(if $(QUICK),,$(PY) -m pytest -q -m slow)

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_sph.py
	$(PY) benchmarks/bench_fem.py

lint: $(STAMP)
	$(PY) -m ruff check sph fem_reference verification tests

clean:
	rm -rf $(VENV) .numba_cache
