#!/usr/bin/env bash
# Set up .venv and run the test suite. `make test` and `.ci/run` both call this.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh || exit 1
VENV=${VENV:-.venv}
"$VENV/bin/python" -m pytest tests "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: treating as a failure"
  exit 1
fi
exit "$rc"
