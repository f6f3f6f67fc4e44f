# pre-commit install  (runs ruff, as `make lint` and CI do, on the files of each commit)
# Local hooks: they use the ruff of the active environment (`pip install -e ".[dev]"`), so no hook
# repository has to be downloaded.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
