# Before each commit (`pre-commit install` once): ruff's lint, ruff's format check and the import
# rules of docs/architecture.md. Every hook is local and runs the project's own .venv (`make
# venv-test`), so the versions are pyproject's pins and nothing is downloaded. `make check` runs
# these and mypy and the fast tests; `make test` (CI) runs every check and every test.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format --check (fix with `make format`)
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: import-rules
        name: import rules (tests/unit/test_import_rules.py)
        entry: .venv/bin/pytest -q -p no:cacheprovider tests/unit/test_import_rules.py
        language: system
        pass_filenames: false
        files: ^(server/|analysis/|docs/architecture\.md$|tests/unit/test_import_rules\.py$)
