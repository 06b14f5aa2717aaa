#!/usr/bin/env bash
# Create (once) and update (when pyproject.toml changes) the project's virtual environment in
# .venv at the repository root. Sourced by the other scripts; safe to run on its own.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python_bin="${PYTHON:-python3.11}"
command -v "$python_bin" >/dev/null 2>&1 || python_bin=python3
if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv with $("$python_bin" --version)" >&2
  "$python_bin" -m venv "$venv"
fi
stamp="$venv/.installed-$(sha256sum "$root/pyproject.toml" | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "[setup] installing the project and its dependencies (first run takes a few minutes)" >&2
  log="$venv/pip-install.log"
  # torch==2.13.0 is pinned in pyproject.toml: pip takes the CPU build that lies on this disk.
  if ! "$venv/bin/python" -m pip install -e "$root[test]" >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "[setup] pip install failed; full log: $log" >&2
    exit 1
  fi
  rm -f "$venv"/.installed-*
  touch "$stamp"
fi
