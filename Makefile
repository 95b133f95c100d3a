# The two commands of the README: `make demo` and `make test`. Both set up
# everything on a fresh machine: the system library open3d needs, the
# virtual environment, and the project with its test extras.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo bench clean system-deps

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest

demo: $(STAMP)
	$(BIN)/skyfuse plan examples/motala/goal.json --fleet examples/motala/fleet.yaml --out out/plan

bench: $(STAMP)
	$(BIN)/python benchmarks/plan_scale.py --runs 3
	$(BIN)/python benchmarks/mapping_throughput.py --runs 5
	$(BIN)/python benchmarks/terrain_accuracy.py --runs 5
	$(BIN)/python benchmarks/sensor_terrain.py --runs 3
	$(BIN)/python benchmarks/registration_table.py --runs 3
	$(BIN)/python benchmarks/radar_pipeline.py
	$(BIN)/python benchmarks/estimation_accuracy.py
	$(BIN)/python benchmarks/bus.py --runs 5

# open3d links against libusb-1.0 on Linux; install it when the loader lacks it.
system-deps:
	@if [ "$$(uname -s)" = "Linux" ] && ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 for open3d"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) out .pytest_cache
