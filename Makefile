# The README's commands. `make demo` and `make test` do all the set-up on a fresh machine.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEBS    := python3-venv libusb-1.0-0 libgl1 libegl1 libvulkan1 mesa-vulkan-drivers liburdfdom-tools xvfb xauth xdotool
# pybullet publishes wheels for CPython 3.10 and 3.11 only; pip builds it from source on newer ones
BUILD_DEBS := g++ python3-dev
SCENARIO ?= open-field
# the venv's own interpreter on CPython 3.11, x86-64 Linux with glibc 2.35 or newer gets the versions the tests last
# passed with (constraints.txt); elsewhere, the newest pyproject.toml allows (the pinned wheels may not exist there)
PINNED  := import platform as p, sys; c = p.libc_ver(); ok = sys.version_info[:2] == (3, 11) and p.machine() == "x86_64" \
	and c[0] == "glibc" and tuple(map(int, c[1].split(".")[:2])) >= (2, 35); print("-c constraints.txt" if ok else "")
PYTEST_ARGS ?=

.PHONY: setup demo test bench lint clean debs

setup: $(STAMP)

# Debian packages the venv, open3d (libOpen3D links libusb, libGL and libEGL), the URDF checks and the GUI tests
# (a virtual X display) need;
# installed only when absent (we run as root, or through sudo).
debs:
	@need="$(DEBS)"; $(PY) -c 'import sys; sys.exit(sys.version_info < (3, 12))' && need="$$need $(BUILD_DEBS)"; \
	missing=""; for p in $$need; do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "apt-get install:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml Makefile constraints.txt
	@$(MAKE) --no-print-directory debs
	@$(BIN)/python -m pip --version >/dev/null 2>&1 || $(PY) -m venv --clear $(VENV)  # none, or a broken one
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $$($(BIN)/python -c '$(PINNED)') -e '.[dev]'
	@touch $@

demo: setup
	$(BIN)/csmc run $(SCENARIO) --controller csmc --out runs/demo

test: setup
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: setup
	$(BIN)/python tools/bench.py all

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
