# flexbase_control: the two commands a new user needs are `make experiment` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: setup test lint experiment bench reproduce clean

setup: $(STAMP)

# Re-runs only when the declared dependencies change (idempotent).
$(STAMP): setup.py setup.cfg package.xml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[runtime,test]'
	@# compile the control and estimator kernels once (numba's on-disk cache), so the nodes start in seconds
	$(BIN)/python -c "from flexbase_control.core.controller import compile_kernels as c; print(f'kernels compiled in {c():.0f} s')"
	touch $(STAMP)

lint: setup
	$(BIN)/ruff check .

test: setup lint
	$(BIN)/python -m pytest

# The main job: the release scenario (Section VI) for the four laws over ROS in simulation.
experiment: setup
	$(BIN)/flexbase-experiment --scenario release --laws pa,lvd,ivd,ci --transport ros --out $(OUT)/experiment

# Performance figures of this machine (README, "Performance").
bench: setup
	$(BIN)/flexbase-bench

# The paper's comparison, claims and gain sweeps, offline, into $(OUT)/reproduce; then docs/results.md and the README's results block (--write-docs).
reproduce: setup
	$(BIN)/flexbase-reproduce --out $(OUT)/reproduce --jobs 2 --write-docs .

clean:
	rm -rf $(VENV) build install log *.egg-info .pytest_cache .ruff_cache
