# pre-commit install  (the same checks scripts/test.sh runs before pytest, with the locked tool versions)
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: uv run --locked ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: uv run --locked ruff format --check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (public interfaces, pyproject.toml [tool.mypy])
        entry: uv run --locked mypy
        language: system
        pass_filenames: false
        types: [python]
