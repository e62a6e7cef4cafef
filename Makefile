# DMIN-serve. Two commands on a fresh machine with Python 3.11:
#   make serve   install the service into .venv and start it with the bundled model
#   make test    install everything the tests need into .venv and run the whole suite

PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
HOST   ?= 127.0.0.1
PORT   ?= 8000
PYTEST_ARGS ?=
# The Blender add-on's tests run headless Blender (the bpy module) in an interpreter of its own,
# because bpy pins its own numpy; set DMIN_BLENDER_PYTHON to use one you have.
BLENDER_VENV ?= .venv-blender
BPY ?= bpy==5.0.1
BLENDER_DEP := $(if $(DMIN_BLENDER_PYTHON),,$(BLENDER_VENV)/.bpy)
# The preview page's browser test drives Chromium with playwright-core (tests/web, npm ci).
WEB_DEP := $(if $(shell command -v npm 2>/dev/null),tests/web/node_modules/.package-lock.json,)

.PHONY: serve test install install-dev blender lint bench wheel clean

$(BIN)/python:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found (set PYTHON=...)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# The base install is the service (numpy, onnxruntime, FastAPI; no torch, no scipy).
$(VENV)/.serve: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e .
	@touch $@

# The tests also train and export a little (dmin-train in train/: dmin train, dmin export; the
# train extra pins torch==2.13.0) and run dmin batch on a local Ray instance (the cluster extra).
$(VENV)/.dev: pyproject.toml train/pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[dev,train,cluster,jit]' -e ./train
	@touch $@ $(VENV)/.serve

tests/web/node_modules/.package-lock.json: tests/web/package-lock.json
	cd tests/web && npm ci --no-audit --no-fund --loglevel=error

$(BLENDER_VENV)/.bpy:
	$(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install --quiet '$(BPY)'
	@touch $@

install: $(VENV)/.serve
install-dev: $(VENV)/.dev
blender: $(BLENDER_VENV)/.bpy

serve: $(VENV)/.serve
	$(BIN)/dmin serve --host $(HOST) --port $(PORT)

# pytest exits 5 when it collects no test: say so and succeed (make would turn it into 2).
test: $(VENV)/.dev $(BLENDER_DEP) $(WEB_DEP)
	@rc=0; $(BIN)/python -m pytest $(PYTEST_ARGS) || rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make: pytest collected no tests"; exit 0; fi; exit $$rc

lint: $(VENV)/.dev
	$(BIN)/ruff check .

# Speed of the running service (loopback only); see docs/benchmarks.md "Service speed".
bench: $(VENV)/.dev
	$(BIN)/python -m scripts.bench_service

wheel: | $(BIN)/python
	$(BIN)/pip wheel --no-deps --wheel-dir dist .

clean:
	rm -rf $(VENV) $(BLENDER_VENV) build dist *.egg-info
