# Two commands on a fresh machine: `make run` and `make test`. Everything else is set up on demand.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
MODEL  ?= models/nanodet-m/nanodet-m-int8.onnx
DEMO   := var/demo-walk.mp4

.PHONY: venv model run test bench lint clean screenshots

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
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
run: $(STAMP) $(MODEL) $(DEMO)
	MOHE_DEFAULT_CAMERA=$${MOHE_DEFAULT_CAMERA:-mohe-paper-00} $(BIN)/mohe serve

test: $(STAMP) $(MODEL)
	$(BIN)/python -m pytest -q

# The README's pictures of the web UI, taken by the browser tests (headless Chromium).
screenshots: $(STAMP) $(MODEL)
	MOHE_DOCS_SCREENSHOTS=1 $(BIN)/python -m pytest -q tests/web

bench: $(STAMP) $(MODEL)
	$(BIN)/python -m bench

lint: $(STAMP)
	$(BIN)/ruff check app tests bench
	$(BIN)/mypy app

clean:
	rm -rf $(VENV) .build-venv models var
