# `make demo` and `make test` bootstrap .venv first; the bootstrap is idempotent (a stamp per input).
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.dppipe-stamp
DEB_STAMP := $(VENV)/.deb-stamp
DEB_PACKAGES := libusb-1.0-0 libegl1 libgl1 libgles2 libosmesa6 chromium
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export PLAYWRIGHT_CHROMIUM_EXECUTABLE ?= /usr/bin/chromium

.PHONY: venv demo test bench clean-venv

$(DEB_STAMP):
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing" >&2; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing) >&2 \
	  || { echo "could not install$$missing (need root and apt)" >&2; exit 1; }; \
	fi
	@mkdir -p $(VENV) && touch $@

$(STAMP): pyproject.toml | $(DEB_STAMP)
	@test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q torch==2.13.0
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	@touch $@

# The embedded hand tracker's model is built from a wheel on PyPI (see `dppipe models fetch`).
MODELS_DIR ?= models
$(MODELS_DIR)/models.json: | $(STAMP)
	@$(VENV)/bin/dppipe models fetch --dest $(MODELS_DIR) >/dev/null \
	  || echo "warning: could not build the hand tracker model; tests that need it skip" >&2

venv: $(DEB_STAMP) $(STAMP) $(MODELS_DIR)/models.json

demo: venv
	$(VENV)/bin/dppipe demo

test: venv
	$(VENV)/bin/python -m pytest

BENCH_STAMP := $(VENV)/.bench-stamp
$(BENCH_STAMP): pyproject.toml | $(STAMP)
	$(VENV)/bin/python -m pip install -q -e '.[test,bench]'
	@touch $@

bench: venv $(BENCH_STAMP)
	@for f in bench/*.py; do echo "# $$f" >&2; $(VENV)/bin/python $$f $(BENCH_ARGS) || exit 1; done

clean-venv:
	rm -rf $(VENV)
