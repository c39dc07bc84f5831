# skyline-gimbal: `make run` and `make test` do all the set-up on a fresh machine.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

# Mesa EGL + llvmpipe for headless MuJoCo rendering (Debian package names).
APT_PKGS := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglx-mesa0 libgles2

PEERS := mavproxy==1.8.75 mavsdk==4.1.0

SOAK_MINUTES ?= 1

.PHONY: run test bench deps install lint format protocol clean

$(STAMP): pyproject.toml Makefile
	@$(MAKE) --no-print-directory deps
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[all]"
	@# MAVLink peers for the telemetry tests. --no-deps: MAVProxy declares its GUI stack
	@# (vtk, wx-era opencv-python that would replace our headless OpenCV) as hard
	@# requirements; its daemon mode needs only pymavlink and pyserial, already installed.
	$(PY) -m pip install --quiet --no-deps $(PEERS)
	@touch $@

install: $(STAMP)

deps:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "warning: missing Debian packages:$$missing (run make as root, or apt-get install them)"; fi; \
	fi

run: $(STAMP)
	$(PY) -m skyline_gimbal run --board sim --scenario demo --log runs/demo.mcap \
	  --report runs/demo.json --plot runs/demo.png
	@cat runs/demo.json

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	@# Open3D 0.19 is the registration and reconstruction benchmarks' peer (not a runtime need)
	$(PY) -m pip install --quiet -e ".[geometry-bench]"
	SOAK_MINUTES=$(SOAK_MINUTES) $(PY) bench/run_all.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .

clean:
	rm -rf runs .pytest_cache .ruff_cache
