# `pip install pre-commit && pre-commit install`: ruff's lint (as .ci/run runs it) and its
# formatter on the files of each commit.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff
      - id: ruff-format
