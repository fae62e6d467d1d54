#!/usr/bin/env bash
# The whole cagecap test suite, from a fresh checkout: creates .venv, installs cagecap with its
# test extras, installs Debian's chromium for the dashboard test when it can (root + apt-get),
# then runs the same gates as CI: ruff, the import-layer contract, mypy, pytest (warnings are errors).
# Usage: bash tests/run.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "== installing Debian chromium for the dashboard test"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null 2>&1 \
      || echo "note: could not install chromium; the browser test will be skipped"
  else
    echo "note: chromium is not installed (apt-get install chromium); the browser test will be skipped"
  fi
fi
if command -v chromium >/dev/null 2>&1; then
  export CAGECAP_REQUIRE_BROWSER=1  # chromium is here: the dashboard's browser test must run, not skip
fi
echo "== ruff"
.venv/bin/ruff check .
# The static checkers read the package under its installed name (cagecap.*) from a tree of links to
# the repository's folders: they cannot follow the editable install's import hook.
mkdir -p build/typecheck/cagecap
for pkg in core detect acquire track synth server rig_configs; do
  ln -sfn "../../../$pkg" "build/typecheck/cagecap/$pkg"
done
echo "== import layers (import-linter, the contract in pyproject.toml)"
PYTHONPATH=build/typecheck .venv/bin/lint-imports --no-cache
echo "== mypy"
.venv/bin/mypy
echo "== pytest"
.venv/bin/python -m pytest "$@"
