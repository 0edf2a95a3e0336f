#!/usr/bin/env bash
# Runs the Python client tests in the repository's ignored .venv/ (created on demand): installs
# the fare-client package (pip install ./clients/python) and the test tools, then runs pytest
# against a real `fare serve` (the embedded default, started on 127.0.0.1:0 by the tests).
# Arguments go to pytest.
#   tests/python/run.sh -rs
#   FARE_SERVE_CMD="target/release/fare serve" tests/python/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=.venv
[[ -x $VENV/bin/python ]] || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q -r tests/python/requirements.txt
# pip rebuilds and reinstalls a local folder every time: the tests see the working tree's copy.
"$VENV/bin/pip" install -q ./clients/python
export PYTHONDONTWRITEBYTECODE=1
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/python "$@"
