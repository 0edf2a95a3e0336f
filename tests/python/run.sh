#!/usr/bin/env bash
# Runs the Python robot client tests in the repository's ignored .venv/ (created on demand).
#   tests/python/run.sh                        # against target/debug/fare serve
#   FARE_REQUIRE_SERVING=1 tests/python/run.sh # also require the episode to stream
#   FARE_SERVE_CMD=target/debug/fare-test-double-server FARE_REQUIRE_SERVING=1 tests/python/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=.venv
[[ -x $VENV/bin/python ]] || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q -r tests/python/requirements.txt
export PYTHONDONTWRITEBYTECODE=1
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/python "$@"
