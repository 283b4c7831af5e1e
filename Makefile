# PSN Lab: `make run` installs and starts the platform; `make test` installs and runs every check
# (lint, format, types) and then every test (CI: .ci/run); `make check` is the quick check before
# a commit (lint, format, types, fast tests), and .pre-commit-config.yaml runs its quickest part.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: venv venv-test run test test-fast check lint format format-check typecheck bench system-deps clean

venv: $(VENV)/.installed  ## create .venv and install the project (idempotent)

$(VENV)/.installed: pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	@# numba compiles the workers' kernels into its on-disk cache here, once, and not in the first
	@# server's fork server, whose every worker would then carry the compiler's leftovers (resident
	@# 216 MB a worker against 181: docs/performance.md, "Worker memory")
	$(BIN)/python -c "import server.study.preload"
	@touch $@

venv-test: $(VENV)/.installed-test  ## .venv plus the test dependencies

$(VENV)/.installed-test: $(VENV)/.installed
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $@

run: venv  ## migrate data/psnlab.sqlite, create the demo study, serve on 127.0.0.1:8000
	$(BIN)/psnlab serve --demo --host 127.0.0.1 --port 8000

system-deps:  ## Debian chromium and postgresql for the browser and storage tests
	@bash scripts/system-deps.sh

# Every check first (its prerequisites: ruff, ruff format --check, mypy), then the whole suite.
test: venv-test system-deps lint format-check typecheck  ## every check, then every test
	$(BIN)/pytest

# Unit tests and the quick integration tests: no browser, no PostgreSQL server, nothing marked
# slow (tests/conftest.py applies the markers by folder, fixture and tests/slow.txt). Under 2
# minutes on 2 cores: 74 s wall on 2026-12-14 with the machine shared (load average 4-5).
FAST := not browser and not postgres and not slow

test-fast: venv-test  ## the fast tests (make test runs them all)
	$(BIN)/pytest -q -m "$(FAST)"

check: lint format-check typecheck test-fast  ## ruff, ruff format --check, mypy, the fast tests

lint: venv-test
	$(BIN)/ruff check .

format-check: venv-test
	$(BIN)/ruff format --check .

format: venv-test  ## ruff format (line length 100; the excluded files are in pyproject.toml)
	$(BIN)/ruff format .

# mypy with the pydantic plugin on all of server/ and analysis/ (pyproject's [tool.mypy]).
typecheck: venv-test
	$(BIN)/mypy

clean:
	rm -rf $(VENV) .pytest_cache tests/artifacts
