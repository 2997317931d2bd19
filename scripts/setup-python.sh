#!/usr/bin/env bash
# Python packages for the external sonar drivers (examples/hil_sonar.py, drivers/python, run
# from the repository via PYTHONPATH) and their tests.
# Idempotent: skips pip when both import.
set -euo pipefail
PY="${PYTHON:-python3}"
if "$PY" -c 'import zenoh, cbor2' 2>/dev/null; then
    exit 0
fi
echo "setup-python: installing eclipse-zenoh and cbor2 from PyPI"
"$PY" -m pip install --quiet --disable-pip-version-check 'eclipse-zenoh>=1.10,<2' 'cbor2>=5'
