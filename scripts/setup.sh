#!/usr/bin/env bash
# Fresh-machine set-up: a virtual environment with sarcd and its test tools. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# pip's build chatter goes to a log, shown only if the install fails.
if ! .venv/bin/python -m pip install -q -e '.[test,plot,udp]' > .venv/pip-install.log 2>&1; then
    cat .venv/pip-install.log >&2
    exit 1
fi
