# isobath — the targets are the interface.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
PLANNER ?= mcts-tr
STEPS   ?= 100
SEED    ?= 0
CLOCK   ?= lockstep
OUT     ?=


.PHONY: setup mission test test-long unit contract integration bench lint terrain clean help \
	docker-setup base-image image compose-test soak hog iproute2

help:
	@echo "make mission   set up and run a simulated mission (PLANNER=$(PLANNER) STEPS=$(STEPS) SEED=$(SEED) CLOCK=$(CLOCK))"
	@echo "make test      set up and run the tests (unit, contract, integration) but the long ones"
	@echo "make test-long the long acceptance cases (MAVLink missions, the real-time fault matrix)"
	@echo "make bench     run the benchmarks and print their figures"
	@echo "make soak      the chaos soak: a 1,000-step x50 mission with random faults (SOAK_ARGS=...)"
	@echo "make hog       keep HOG=2 CPU cores busy (to run the tests on a loaded machine)"
	@echo "make lint      ruff"
	@echo "make compose-test  build the image and run a mission (and a fault) under docker compose"
	@echo "make image     build the docker image (BASE_IMAGE=... or built from Debian's packages)"

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -e ".[dev]"
	$(VPY) -c "from services.planner.core.planners import warm_up; warm_up(); from domain.objective import warm_up; warm_up()"  # compile numba kernels once
	touch $(STAMP)

# the live view's browser test drives Debian's chromium (tests/integration/test_view.py)
CHROMIUM := /usr/bin/chromium
$(CHROMIUM):
	@[ "$$(id -u)" = 0 ] || { echo "error: $(CHROMIUM) is missing; as root: apt-get install -y chromium" >&2; exit 1; }
	apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium

# the network-namespace test (tests/integration/test_netns.py) needs ip and tc: installed
# when missing and root (CI); a non-root run without them skips that test, saying why
iproute2:
	@command -v ip >/dev/null && command -v tc >/dev/null || [ "$$(id -u)" != 0 ] || \
	  { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q iproute2; }

setup: $(STAMP) $(CHROMIUM) iproute2

mission: $(STAMP)
	$(VENV)/bin/isobath mission --planner $(PLANNER) --steps $(STEPS) --seed $(SEED) --clock $(CLOCK) $(if $(OUT),--out $(OUT),)

# two workers (pytest-xdist), a test file at a time each: the integration tests mostly wait
# on their processes, and a file's tests may share one stack or mission (module fixtures)
test: $(STAMP) $(CHROMIUM) iproute2
	$(VPY) -m pytest -q -n 2 --dist loadfile -m "not long" tests

# the long acceptance cases (the MAVLink missions, the real-time fault matrix: about 25 min
# with two workers); not yet in .ci/run (no whole run of them has passed yet)
test-long: $(STAMP) $(CHROMIUM) iproute2
	$(VPY) -m pytest -q -n 2 --dist loadfile -m long tests

unit: $(STAMP)
	$(VPY) -m pytest -q tests/unit

contract: $(STAMP)
	$(VPY) -m pytest -q tests/contract

integration: $(STAMP) $(CHROMIUM) iproute2
	$(VPY) -m pytest -q tests/integration

bench: $(STAMP)
	$(VPY) -m bench

# the chaos soak (bench/bench_soak.py; python -m bench.bench_soak --help for SOAK_ARGS)
SOAK_ARGS ?=
soak: $(STAMP)
	$(VPY) -m bench.bench_soak $(SOAK_ARGS)

# a CPU hog beside the tests: make hog HOG=2 (Ctrl-C stops it; tools/hog.py)
HOG ?= 2
hog:
	$(PY) -m tools.hog $(HOG)

lint: $(STAMP)
	$(VENV)/bin/ruff check proto domain common services sim isobath tests bench tools

# --- docker (docs/design.md §5): the base image is built from Debian's packages when no registry is
# reachable; pass BASE_IMAGE=python:3.11-slim-bookworm where one is
BASE_IMAGE ?= isobath-base:bookworm

docker-setup:
	sh tests/compose/setup_docker.sh

base-image: docker-setup
	@if [ "$(BASE_IMAGE)" = "isobath-base:bookworm" ]; then sh tests/compose/base_image.sh; fi

image: base-image
	docker build --network host --build-arg BASE_IMAGE=$(BASE_IMAGE) -t isobath:latest .

compose-test: $(STAMP) docker-setup
	BASE_IMAGE=$(BASE_IMAGE) $(VPY) tests/compose/run.py

terrain: $(STAMP)
	$(VPY) -m sim.claytor --out configs/claytor_terrain.npz

clean:
	rm -rf $(VENV) runs .pytest_cache
