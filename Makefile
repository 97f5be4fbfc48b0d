# Two commands on a fresh machine: `make run` and `make test`. Everything else is set up on demand.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
MODEL  ?= models/nanodet-m/nanodet-m-int8.onnx
DEMO   := var/demo-walk.mp4

LOCK   := requirements-dev.lock
# Resolved for the machines this runs on (CPython 3.11, Linux x86_64); hashes of every file.
LOCK_FLAGS := --quiet --generate-hashes --python-version 3.11 \
	--python-platform x86_64-manylinux_2_28 --custom-compile-command 'make lock' $(LOCK_ARGS)
BUILD_DEPS := printf 'setuptools>=77\nwheel\n'

.PHONY: venv model run test test-fast bench lint lock clean screenshots

# The venv: every package at the version and hash in the lock, then mohe itself (no deps).
$(STAMP): $(LOCK) pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

$(MODEL): | $(STAMP)
	$(BIN)/mohe models fetch

model: $(STAMP)
	$(BIN)/mohe models fetch

# The looping clip the shipped demo-walk camera pulls (rendered, never committed).
$(DEMO): | $(STAMP)
	$(BIN)/python -m bench.demo_video $@

# The embedded default: the shipped profiles, the paper's scene-00 camera when none is named.
# SIGHUP ignored from the start (an ignored signal stays ignored across exec) until the
# service catches it to reload: a hangup before Python runs cannot end it.
run: $(STAMP) $(MODEL) $(DEMO)
	trap '' HUP; MOHE_DEFAULT_CAMERA=$${MOHE_DEFAULT_CAMERA:-mohe-paper-00} exec $(BIN)/mohe serve

# Every test (CI runs this); `make test-fast` leaves out the ones marked slow, for development.
# Two pytest-xdist workers per core, at most 4 (many tests wait on servers they started, so
# a second worker keeps the core busy meanwhile; `make test TEST_JOBS=0` runs in this
# process): each test module stays on one worker (its module-scoped app is started once), and
# a group marked `xdist_group` runs on one worker, one test after another.
# Only the plugins the suite uses are loaded: pytest rewrites the asserts of every module of
# an installed plugin's package it loads by itself (schemathesis', hypothesis', anyio's),
# about 1.5 CPU s in each worker, where the suite only calls hypothesis and schemathesis.
TEST_JOBS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); echo $$(( 2 * n > 4 ? 4 : 2 * n )))
PLUGINS   := --disable-plugin-autoload -p xdist -p hypothesispytest
XDIST     := -n $(TEST_JOBS) --dist loadgroup
test: $(STAMP) $(MODEL)
	$(BIN)/python -m pytest -q $(PLUGINS) $(XDIST) $(PYTEST_ARGS)

test-fast: $(STAMP) $(MODEL)
	$(BIN)/python -m pytest -q -m "not slow" $(PLUGINS) $(XDIST) $(PYTEST_ARGS)

# The README's pictures of the web UI, taken by the browser tests (headless Chromium).
screenshots: $(STAMP) $(MODEL)
	MOHE_DOCS_SCREENSHOTS=1 $(BIN)/python -m pytest -q tests/web

bench: $(STAMP) $(MODEL)
	$(BIN)/python -m bench

lint: $(STAMP)
	$(BIN)/ruff check app tests bench
	$(BIN)/mypy app

# The lock files, from pyproject.toml (existing pins kept; `make lock LOCK_ARGS=--upgrade` moves
# every package to its newest allowed version): the dev venv's, the image's (the service and
# its `int8` extra, at the dev lock's versions) and the model conversion's build venv.
lock: $(STAMP)
	$(BUILD_DEPS) | $(BIN)/uv pip compile pyproject.toml - --extra dev $(LOCK_FLAGS) -o $(LOCK)
	$(BUILD_DEPS) | $(BIN)/uv pip compile pyproject.toml - --extra int8 -c $(LOCK) \
	    $(LOCK_FLAGS) -o requirements.lock
	$(BIN)/python -c 'from app.models.provision import BUILD_REQUIREMENTS as r; print(*r, sep="\n")' \
	    | $(BIN)/uv pip compile - $(LOCK_FLAGS) -o app/models/build-venv.lock

clean:
	rm -rf $(VENV) .build-venv models var
