# RugBot companion: two commands do everything.
#   make paper  -- set up, then regenerate every table and figure at paper scale into figures/
#   make test   -- set up, then run the test suite (this is what CI runs)
# make setup is the shared, idempotent set-up; make quick runs the whole paper at quick scale.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.rugbot-installed
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: setup osmesa chromium paper quick test lock

setup: $(STAMP) osmesa

# The virtual environment, rebuilt only when the lock or the package metadata changes.
$(STAMP): environment.lock pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r environment.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -c "from rugbot.runner import install_kernel; install_kernel()"
	@touch $(STAMP)

# MuJoCo renders headless through OSMesa; install Debian's libosmesa6 only when it is missing.
osmesa:
	@ldconfig -p | grep -q libOSMesa.so || { \
	  echo "installing libosmesa6 (headless OpenGL for MuJoCo rendering)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq libosmesa6 >/dev/null; }

# The browser test (tests/test_browser.py) drives JupyterLab in Debian's Chromium; make test runs it
# when Chromium is there and skips it otherwise. Not part of setup; .ci/run calls it, so CI always has it.
chromium:
	@command -v chromium >/dev/null || { \
	  echo "installing chromium (tests/test_browser.py drives JupyterLab in it)"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium >/dev/null; }

# --log-output: the master's progress lines (each section's start and end, each finished run,
# each epoch) in the terminal; --no-progress-bar: those lines replace papermill's cell counter.
PAPERMILL := $(VENV)/bin/papermill --log-output --no-progress-bar

paper: setup
	$(PAPERMILL) notebooks/00_paper.ipynb notebooks/executed/00_paper.ipynb -p profile paper

quick: setup
	@mkdir -p out/quick/executed
	$(PAPERMILL) notebooks/00_paper.ipynb out/quick/executed/00_paper.ipynb -p profile quick

# Two processes (pytest-xdist), beside the session's quick paper run: the first worker starts that run in the
# background once the tests are collected, and both lower their priority below it; the tests that read it wait
# for it and come last (tests/conftest.py).
# --durations=25 prints the slowest tests, so every run (CI's too) shows where the suite's time goes.
TEST_WORKERS ?= 2

test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=25 tests

# Regenerate environment.lock from the ranges in pyproject.toml (CPython 3.11, Linux x86-64).
lock:
	$(PYTHON) -m venv /tmp/rugbot-piptools && /tmp/rugbot-piptools/bin/pip install --quiet pip-tools
	/tmp/rugbot-piptools/bin/pip-compile --all-extras --strip-extras --no-emit-index-url \
	  --no-emit-find-links --no-header --annotation-style=line -o environment.lock pyproject.toml
