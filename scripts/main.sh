#!/usr/bin/env bash
# The main job: set-up, then sarcd against the drive emulator (two processes) on the paper's
# scenario, with a summary and the paper's figures in out/. The offline simulator runs first,
# as the reference the daemon is compared with.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
mkdir -p out
.venv/bin/sarc-sim --scenario paper --controller sarc --mode sampled --quiet \
    --json out/sim-summary.json --record out/sim-record.csv --plot out/sim-figures
# vcan0 where the kernel has it, else udp_multicast in a private network namespace (root).
# SCHED_FIFO where permitted; without the permission it is a logged warning, not an error.
# config/sarcd-vm.yaml rides through this VM's scheduler stalls (the misses are still counted
# and printed); bench/link.py measures the defaults.
.venv/bin/sarc-rig --duration 10 --rate 1000 --rt-priority 50 --out out/rig \
    --sarcd-config config/sarcd-vm.yaml
echo "simulator: out/sim-summary.json, out/sim-figures/; daemon: out/rig/summary.json, out/rig/figures/"
