# The two set-up commands of the README: `make demo` and `make test`. Both work on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip install --constraint constraints.txt
export MUJOCO_GL ?= egl

.PHONY: demo test install install-test grf test-grf smax test-smax clean

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) --upgrade pip setuptools wheel
	$(PIP) torch==2.13.0
	$(PIP) -e .
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(PIP) -e ".[test,plot]"
	touch $@

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

demo: $(VENV)/.installed
	$(VENV)/bin/marl-lookahead demo

test: $(VENV)/.installed-test
	$(PY) -m pytest -q

# Google Research Football is built from source against these Debian packages (REFERENCE.md).
SUDO := $(shell [ $$(id -u) = 0 ] || echo sudo)
GRF_APT := libgl1-mesa-dev libsdl2-dev libsdl2-image-dev libsdl2-ttf-dev libsdl2-gfx-dev \
	libboost-dev libboost-python-dev libboost-thread-dev libboost-system-dev \
	libboost-filesystem-dev libdirectfb-dev libst-dev mesa-utils

# gfootball's build script runs `python3 -c "import psutil"` and CMake looks for Python on PATH, so the
# venv's bin goes first. --no-deps: gfootball's metadata asks for pygame, which would overwrite the
# pygame-ce that mpe2 installs (same import name); gfootball uses pygame only for keyboard/gamepad play.
$(VENV)/.installed-grf: $(VENV)/.installed-test
	$(SUDO) apt-get update
	$(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
		build-essential cmake $(GRF_APT)
	$(PIP) psutil wheel setuptools six
	PATH="$(abspath $(VENV))/bin:$$PATH" $(PIP) --no-build-isolation --no-deps gfootball==2.10.2
	$(PIP) gym==0.25.2 opencv-python absl-py scipy
	touch $@

grf: $(VENV)/.installed-grf

test-grf: $(VENV)/.installed-grf
	$(PY) -m pytest -q tests/test_grf.py tests/test_grf_import.py

# SMAX (JaxMARL's SMAC-like battles on jax CPU, ~1 GB of packages); its tests skip without it.
$(VENV)/.installed-smax: $(VENV)/.installed-test
	$(PIP) -e ".[smax]"
	touch $@

smax: $(VENV)/.installed-smax

test-smax: $(VENV)/.installed-smax
	$(PY) -m pytest -q -m "slow or not slow" tests/test_smax.py

clean:
	rm -rf $(VENV) build *.egg-info
