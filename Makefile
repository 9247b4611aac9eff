# One-command set-up: every target bootstraps .venv (re-used while requirements.txt is unchanged)
# and builds the package with colcon into install/, the layout `ros2 run` expects.
SHELL := /bin/bash
.DEFAULT_GOAL := help
PYTHON ?= python3
VENV := .venv
REQ_HASH := $(shell sha256sum requirements.txt | cut -c1-16)
STAMP := $(VENV)/.requirements-$(REQ_HASH)
SOURCES := $(shell find hessianforge_ros msg_adapters params launch rviz -type f -not -name '*.pyc') setup.py setup.cfg package.xml

# DDS stays on this host; each make run gets its own domain so parallel runs cannot cross-talk.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import random; print(random.randint(1, 100))')
export FASTRTPS_DEFAULT_PROFILES_FILE := $(CURDIR)/params/fastdds.xml
export RMW_IMPLEMENTATION := rmw_fastrtps_cpp
export PYTHONUNBUFFERED := 1

# Run a command inside the venv with the colcon install sourced.
IN_ENV = source $(VENV)/bin/activate && export AMENT_PREFIX_PATH=$(CURDIR)/$(VENV) && source install/setup.bash &&

DEMO_DIR := bags/demo_street
DEMO_OUT := out/demo

.PHONY: help venv build test test-all demo bench bench-online bench-quality bench-scenes bench-memory soak clean

help:
	@echo "make demo      simulate a street, bag it, replay it into the mapper node, save the mesh"
	@echo "make test      set up everything, build, run the default test suite (< 15 min on 2 cores)"
	@echo "make test-all  also the slow tests"
	@echo "make bench     the speed benchmarks (print tables, write JSON under out/bench)"
	@echo "make bench-online   the node on a street replayed at 10 Hz against the same scans mapped offline"
	@echo "make bench-quality  the reconstruction-quality table (ablation rows and baselines)"
	@echo "make bench-scenes   the quality table on the street, a square and hills (QUALITY_PARAMS=params/demo.yaml: the node's settings)"
	@echo "make bench-memory   memory per part and per km on a 4 km drive, through map and the node"
	@echo "make soak           the node fed 30 minutes at 10 Hz (15 laps of a 500 m street)"

$(STAMP): requirements.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python 3.11 or newer is required")'
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	@echo "installing the pinned requirements into $(VENV) (log: $(VENV)/pip.log)"
	$(VENV)/bin/python -m pip install -r requirements.txt > $(VENV)/pip.log 2>&1 || { tail -n 40 $(VENV)/pip.log; exit 1; }
	touch $(STAMP)

venv: $(STAMP)

# Interface packages the PyPI ROS 2 lacks (tf2_msgs), built into the venv where it cannot import them.
INTERFACES_STAMP := $(VENV)/.interfaces-$(shell cat requirements-interfaces.txt $$(find interfaces -type f | sort) | sha256sum | cut -c1-16)

$(INTERFACES_STAMP): $(STAMP) requirements-interfaces.txt $(shell find interfaces -type f)
	source $(VENV)/bin/activate && bash interfaces/install_missing.sh requirements-interfaces.txt build/interfaces
	touch $(INTERFACES_STAMP)

install/.built: $(STAMP) $(INTERFACES_STAMP) $(SOURCES)
	source $(VENV)/bin/activate && export AMENT_PREFIX_PATH=$(CURDIR)/$(VENV) && \
	  colcon --log-base log build --base-paths . --build-base build --install-base install \
	  --event-handlers console_cohesion- 2>&1 | grep -v -e 'byte-compiling is disabled' -e "doesn't contain any 'local_setup" -e '^$$'
	touch install/.built

build: install/.built

test: build
	$(IN_ENV) python -m pytest -m "not slow" -q

test-all: build
	$(IN_ENV) python -m pytest -q

demo: build
	$(IN_ENV) bash bags/demo.sh $(DEMO_DIR) $(DEMO_OUT)

BENCH_STAMP := $(VENV)/.bench-$(shell sha256sum requirements-bench.txt | cut -c1-16)

$(BENCH_STAMP): $(STAMP) requirements-bench.txt
	@echo "installing the benchmark extras into $(VENV) (log: $(VENV)/pip-bench.log)"
	$(VENV)/bin/python -m pip install -r requirements-bench.txt > $(VENV)/pip-bench.log 2>&1 || { tail -n 40 $(VENV)/pip-bench.log; exit 1; }
	touch $(BENCH_STAMP)

bench: build
	$(IN_ENV) for b in engine mesher refine node; do python bench/bench_$$b.py --out out/bench || exit 1; done

bench-online: build
	$(IN_ENV) python bench/bench_online.py --out out/bench_online

# The README's quality table (~35 min on 2 cores: two rows at a time, one core each); bench_quality.py --help for full-size runs.
bench-quality: build $(BENCH_STAMP)
	$(IN_ENV) python bench/bench_quality.py --out out/bench_quality --frames 100 --columns 1024 \
	  --params params/offline_cpu.yaml --jobs 2

# Every row of the quality table on each simulated scene (street, square, hills), at the settings of
# QUALITY_PARAMS (offline_cpu.yaml: 27-54 min a scene on 2 cores; params/demo.yaml: the node's CPU settings,
# 25-40 min). Scoring four meshes takes 15-30 min of that, most of it the observed region of F whole.
SCENES ?= street square hills
QUALITY_PARAMS ?= params/offline_cpu.yaml
bench-scenes: build $(BENCH_STAMP)
	$(IN_ENV) for s in $(SCENES); do python bench/bench_quality.py --scene $$s --frames 100 --columns 1024 \
	  --params $(QUALITY_PARAMS) --jobs 2 --out out/bench_scenes/$$(basename $(QUALITY_PARAMS) .yaml)/$$s || exit 1; done

bench-memory: build
	$(IN_ENV) python bench/bench_memory.py --km 4 --out out/bench_memory

soak: build
	$(IN_ENV) python bench/bench_memory.py --km 1 --laps 15 --skip-map --out out/soak

clean:
	rm -rf build install log out
