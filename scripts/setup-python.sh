#!/usr/bin/env bash
# Python packages for the example external sonar driver (examples/hil_sonar.py) and its test.
# Idempotent: skips pip when both import.
set -euo pipefail
PY="${PYTHON:-python3}"
if "$PY" -c 'import zenoh, cbor2' 2>/dev/null; then
    exit 0
fi
echo "setup-python: installing eclipse-zenoh and cbor2 from PyPI"
"$PY" -m pip install --quiet --disable-pip-version-check 'eclipse-zenoh>=1.10,<2' 'cbor2>=5'
