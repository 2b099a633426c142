#!/usr/bin/env bash
# Quick-start command 2: set up (with the dev tools) and run the whole test suite: lint, then pytest on 2 workers.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh dev
echo "[test] ruff check"
.venv/bin/ruff check .
echo "[test] pytest"
set +e
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "[test] pytest collected no tests: that is a failure" >&2
  exit 1
fi
exit "$rc"
