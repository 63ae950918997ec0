# Two entry points: `make demo` and `make test`. Both create .venv and install on first use.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
PYTEST_ARGS ?=
DEMO_ARGS ?=
export HF_HUB_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1

.PHONY: demo test loop lint clean browser base
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip setuptools wheel

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[dev,tracking,ray]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/rlpipe demo $(DEMO_ARGS)

loop: $(VENV)/.installed
	$(BIN)/rlpipe loop --root loop-out $(LOOP_ARGS)

test: $(VENV)/.installed-dev browser
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# Remake the committed base datasets/bases/sim-tiny from nothing (about half an hour on 2 cores):
# the pretrain stage with use_committed_base = false, then its artifact committed.
BASE_ROOT ?= base-out
BASE := datasets/bases/sim-tiny
base: $(VENV)/.installed
	rm -rf $(BASE_ROOT)
	RLPIPE_ANON_KEY=rlpipe-demo-key-not-for-production \
	  $(BIN)/rlpipe run pretrain --root $(BASE_ROOT) --config $(BASE)/pipeline.toml
	$(BIN)/python -m pipeline.io.bases $(BASE_ROOT)/pretrain/* $(BASE)

# Headless Chromium renders the gate scorecard in tests/test_scorecard.py (Debian's package;
# about 25 s to install). RLPIPE_SKIP_BROWSER=1 skips both the install and the browser tests.
browser:
	@[ "$$RLPIPE_SKIP_BROWSER" = 1 ] || command -v chromium >/dev/null 2>&1 \
	  || command -v chromium-browser >/dev/null 2>&1 \
	  || { echo "installing Debian chromium for the scorecard browser tests"; \
	       $(SUDO) apt-get update \
	       && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y --no-install-recommends chromium; }

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check pipeline models evals tests bench
	$(BIN)/ruff format --check pipeline models evals tests bench

clean:
	rm -rf $(VENV) demo-out loop-out base-out .pytest_cache
