# The two commands a newcomer runs (see README.md): `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PY_OK := import sys; sys.exit(sys.version_info < (3, 11))
# Where the CMU data lives; tests and the demo read it from here.
MOTIOND_DATA ?= $(abspath ../shared/data)
export MOTIOND_DATA

.PHONY: demo test lint typecheck unit wheel-check clean

$(BIN)/motiond: pyproject.toml
	@# A venv of an older Python (made before, or by another PYTHON) is made again.
	if ! $(BIN)/python -c '$(PY_OK)' 2>/dev/null; then \
	  $(PYTHON) -c '$(PY_OK)' || { echo "motiond needs Python >= 3.11: make PYTHON=python3.11 ..." >&2; exit 1; }; \
	  rm -rf $(VENV) && $(PYTHON) -m venv $(VENV); \
	fi
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

demo: $(BIN)/motiond
	deploy/demo.sh $(BIN) $(MOTIOND_DATA) build/demo

test: lint typecheck unit wheel-check

lint: $(BIN)/motiond
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# mypy cannot follow the editable install's import hook, so it checks a tree of
# links that has the installed package's shape: motiond/{models,io,trainer,daemon}.
typecheck: $(BIN)/motiond
	rm -rf build/typecheck && mkdir -p build/typecheck/motiond
	ln -s $(CURDIR)/src/motiond/* build/typecheck/motiond/
	ln -s $(CURDIR)/models build/typecheck/motiond/models
	ln -s $(CURDIR)/io build/typecheck/motiond/io
	ln -s $(CURDIR)/trainer build/typecheck/motiond/trainer
	ln -s $(CURDIR)/daemon build/typecheck/motiond/daemon
	cd build/typecheck && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p motiond

# One BLAS thread: the matrices are small, tests run fits in parallel processes,
# and serial and parallel fits then sum in the same order.
unit: $(BIN)/motiond
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/pytest

# The built wheel must work on its own: install it into a fresh venv and run it.
wheel-check: $(BIN)/motiond
	rm -rf build/wheel-check && mkdir -p build/wheel-check
	$(BIN)/python -m pip wheel --quiet --no-deps --wheel-dir build/wheel-check .
	$(BIN)/python -m venv build/wheel-check/venv
	build/wheel-check/venv/bin/python -m pip install --quiet build/wheel-check/motiond-*.whl
	cd build/wheel-check && venv/bin/python ../../tests/wheel_smoke.py

clean:
	rm -rf $(VENV) build dist *.egg-info
