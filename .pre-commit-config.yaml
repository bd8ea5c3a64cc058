repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: large-files
        name: no files over 1000 kB
        entry: bash -c 'for f in "$@"; do [ "$(stat -c %s "$f")" -le 1024000 ] || { echo "$f is over 1000 kB"; exit 1; }; done' --
        language: system
