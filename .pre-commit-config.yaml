# pre-commit hooks (`pip install pre-commit && pre-commit install`): the checks .ci/run makes, before each commit.
# Local hooks: they run the pinned ruff and pyright of the test extra (`.ci/setup`), no hook repository is fetched.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: pyright
        name: pyright (basic mode, pyrightconfig.json)
        entry: env PYRIGHT_PYTHON_IGNORE_WARNINGS=1 .venv/bin/pyright
        language: system
        pass_filenames: false  # the whole package, as configured (include / exclude)
        types: [python]
      - id: architecture
        name: import layers and circles (test/test_architecture.py)
        entry: .venv/bin/python -m pytest -q -p no:cacheprovider test/test_architecture.py
        language: system
        pass_filenames: false
        types: [python]
