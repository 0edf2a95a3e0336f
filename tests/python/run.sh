#!/usr/bin/env bash
# Runs the Python robot client tests in the repository's ignored .venv/ (created on demand),
# against a real `fare serve` (the embedded default, started on 127.0.0.1:0 by the tests).
#   tests/python/run.sh
#   FARE_SERVE_CMD="target/release/fare serve" tests/python/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=.venv
[[ -x $VENV/bin/python ]] || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q -r tests/python/requirements.txt
export PYTHONDONTWRITEBYTECODE=1
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/python "$@"
