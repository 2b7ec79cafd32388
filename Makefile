# Two entry points (see README.md): `make run` and `make test`.
# Everything is installed into .venv from PyPI; only python3 (>= 3.11) and make are needed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SCENARIO ?= scenarios/paper-nominal.toml
OUT    ?= runs/paper-nominal

.PHONY: setup run reference test test-real lint bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is needed (found %s)" % sys.version.split()[0])'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(BIN)/loadshare run $(SCENARIO) --out $(OUT)

reference: $(STAMP)
	$(BIN)/loadshare reference $(SCENARIO) --out $(OUT)-reference

# in parallel, two workers per core (pytest-xdist; every test's ports come from the plugin's cross-process
# registry): many tests wait on the wall clock (real-time runs, HEARTBEATs, start-ups), so a second worker per core
# fills the waits (docs/benchmarks.md, "Issue 22, fifth session: the test suite"). Idle workers take tests from busy
# ones (worksteal), and tests/conftest.py puts the known-long tests at the head of every worker's share, so none of
# them starts last. TEST_WORKERS=auto make test runs one worker per core; `--cpu-report=FILE` (pytest) lists what
# each test costs in CPU.
TEST_WORKERS ?= $(shell $(PYTHON) -c 'import os; print(2 * len(os.sched_getaffinity(0)))')
# The package folders are compiled first (skipped when up to date): where PYTHONDONTWRITEBYTECODE is set, as in this
# workplace's sessions, no process writes .pyc files, so each of the suite's ~300 plants, agent hosts and runs would
# compile our modules again from source (0.1-0.27 s of CPU a process importing plant, agents and the CLI, medians).
test: $(STAMP)
	$(BIN)/python -m compileall -q plant agents bridge tools
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal

# opt-in: agents against real SITL autopilots named by LOADSHARE_ARDUCOPTER / LOADSHARE_PX4
# (docs/real-autopilots.md); skipped with a reason when neither is set
test-real: $(STAMP)
	$(BIN)/python -m pytest -q -s -m real_autopilot tests/test_real_autopilots.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

bench: $(STAMP)
	$(BIN)/loadshare bench --quick --out runs/bench

clean:
	rm -rf $(VENV) runs build *.egg-info
