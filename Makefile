# Set-up on a fresh Debian machine with Python 3.11: `make run` and `make test` create .venv on first use.
# Any Python >= 3.10 works too: `make PY=python3.10 run`. `make run` installs the base package only (run + report);
# `make test` adds the test extra (with the sweep and amg extras) so that every test runs.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
CASE ?= cases/dam_break_cylinders.yaml
OUT ?= out/$(basename $(notdir $(CASE)))
ARGS ?=
export TI_SKIP_VERSION_CHECK := ON

.PHONY: run test bench venv clean

$(BIN)/taichi-mps: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	touch $@

$(VENV)/.test-extra: $(BIN)/taichi-mps
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

venv: $(BIN)/taichi-mps

run: venv
	$(BIN)/taichi-mps run $(CASE) -o $(OUT) $(ARGS)
	$(BIN)/taichi-mps report $(OUT) -o $(OUT)/report

test: $(VENV)/.test-extra
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

bench: $(VENV)/.test-extra
	$(BIN)/python -m tools.bench

clean:
	rm -rf $(VENV) out .pytest_cache
