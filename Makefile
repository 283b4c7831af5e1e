# PSN Lab: `make run` installs and starts the platform; `make test` installs and runs every test.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: venv venv-test run test lint bench system-deps clean

venv: $(VENV)/.installed  ## create .venv and install the project (idempotent)

$(VENV)/.installed: pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	@touch $@

venv-test: $(VENV)/.installed-test  ## .venv plus the test dependencies

$(VENV)/.installed-test: $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $@

run: venv  ## migrate data/psnlab.sqlite, create the demo study, serve on 127.0.0.1:8000
	$(BIN)/psnlab serve --demo --host 127.0.0.1 --port 8000

system-deps:  ## Debian chromium and postgresql for the browser and storage tests
	@bash scripts/system-deps.sh

test: venv-test system-deps  ## the whole suite
	$(BIN)/ruff check .
	$(BIN)/pytest

lint: venv-test
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache tests/artifacts
