#!/usr/bin/env bash
# The main job: set-up, then the paper's scenario, with a summary and the paper's figures in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p out
.venv/bin/sarc-sim --scenario paper --controller sarc --mode sampled \
    --json out/sim-summary.json --record out/sim-record.csv --plot out/sim-figures
echo "summary: out/sim-summary.json  record: out/sim-record.csv  figures: out/sim-figures/"
