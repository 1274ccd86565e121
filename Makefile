# Two entry points for a fresh machine: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONHASHSEED := 0

.PHONY: setup demo test lint pytest clean browser

setup: $(STAMP)

# torch first, pinned to the CPU wheel, so no dependency pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev,encoders,tensorboard,droid]'
	$(BIN)/pip install --quiet --no-deps robosuite==1.5.2
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/pointworld demo --out outputs/demo

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

# The viewer tests (tests/viz) drive a real headless browser: Debian's chromium, installed when absent.
browser:
	@command -v chromium >/dev/null || (apt-get update -qq && apt-get install -y -qq chromium) \
		|| echo 'make browser: could not install chromium (not root?); the browser tests in tests/viz will skip'

pytest: $(STAMP) browser
	$(BIN)/pytest

test: lint pytest

clean:
	rm -rf $(VENV) outputs .pytest_cache .ruff_cache
