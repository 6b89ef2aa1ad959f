# `pre-commit install` once; then ruff, ruff-format, mypy and lint-imports (the layer contracts) run on every commit (`pre-commit run -a` for all files).
# The hooks run the tools of the project's own venv (`bash scripts/setup.sh` makes it), so the commit hook checks
# with exactly the versions and settings CI uses, and mypy sees the project's dependencies.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff-format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: lint-imports
        name: lint-imports
        entry: .venv/bin/lint-imports
        language: system
        types: [python]
        pass_filenames: false
