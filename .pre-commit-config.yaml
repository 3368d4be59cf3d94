# What CI checks first, before each commit (docs/development.md#before-a-commit). Local hooks only: each runs a
# tool of the project's environment (pip install -e ".[dev]"), found on PATH, so nothing is downloaded.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: bookkeeping-blocks
        name: the five bookkeeping blocks agree
        entry: python tests/test_layout.py --check
        language: system
        pass_filenames: false
        files: ^(algos/.*\.py|tests/test_layout\.py)$
