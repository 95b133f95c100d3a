# The two commands of the README: `make demo` and `make test`. Both set up
# everything on a fresh machine: the system library open3d needs, the
# virtual environment, and the project (`make test` with its test extras;
# `make demo` needs only the project, which keeps a fresh clone's demo fast).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RUN_STAMP := $(VENV)/.installed-run

.PHONY: test demo bench clean system-deps

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -n 2 --dist loadfile -m "not serial"
	$(BIN)/python -m pytest -m serial

demo: $(RUN_STAMP)
	$(BIN)/skyfuse demo --out out/demo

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
	touch $(STAMP) $(RUN_STAMP)

# The project alone; an environment with the test extras has it already.
$(RUN_STAMP): pyproject.toml | system-deps
	@if [ -f $(STAMP) ] && [ $(STAMP) -nt pyproject.toml ]; then touch $(RUN_STAMP); else \
		$(PYTHON) -m venv $(VENV) && \
		$(BIN)/python -m pip install -q --upgrade pip && \
		$(BIN)/python -m pip install -q -e . && \
		touch $(RUN_STAMP); fi

clean:
	rm -rf $(VENV) out .pytest_cache
