#!/bin/sh
# Runs inside the vcan guest (tests/vcan/run.sh boots it): bring up vcan0, run the vcan-marked
# tests against it, leave JUnit XML and the exit code in tests/vcan/results/ for the host.
set -u
cd "$(dirname "$0")/../.."
R=tests/vcan/results
mkdir -p "$R"
if ! { modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0; }; then
    echo "could not create vcan0 in the guest" > "$R/error"
    echo 1 > "$R/rc"
    exit 1
fi
ip -d link show vcan0 > "$R/vcan0.txt"
# The emulated guest is 13-50x slower than the host on Python code: rates and bounds are
# explained in tests/test_link_twoproc.py.
export SARC_VCAN_RATE=50 SARC_VCAN_SARCD_CONFIG=tests/vcan/sarcd-guest.yaml \
    SARC_VCAN_EMULATOR_CONFIG=tests/vcan/emulator-guest.yaml SARC_VCAN_FIXTURES="$R/fixtures" \
    PYTHONDONTWRITEBYTECODE=1
# A fresh emulated guest runs any code the first time far slower than after (QEMU translates
# each block of it once; the 9p file system fills its page cache): the first test, the cia402
# run, overran 94 of 251 slots cold and 39 warm (two runs in one guest), and in one CI run the
# cold one faulted. So the workload runs once, unjudged, before the tests: the CiA 402 run,
# the widest of them (python-canopen, the EDS, candump).
start=$(date +%s)
.venv/bin/python -m tests.twoproc converge_cia402 --bus vcan --out "$R/warm-up" \
    --rate "$SARC_VCAN_RATE" --sarcd-config "$SARC_VCAN_SARCD_CONFIG" \
    --emulator-config "$SARC_VCAN_EMULATOR_CONFIG" > "$R/warm-up.json" 2> "$R/warm-up.txt"
rc=$?
{ printf 'vcan: warm-up run (converge_cia402, not judged): exit %s, %s s; ' "$rc" \
      "$(( $(date +%s) - start ))"
  .venv/bin/python - "$R/warm-up.json" 2>&1 <<'PY' | tail -1
import json, sys
s = json.loads(open(sys.argv[1]).read().splitlines()[-1])["summary"]
slots = s["cycles"] + s["skipped_slots"]
print(f"{s['state']}, faults {s['faults'] or 'none'}, {s['overruns']} of {slots} slots overran")
PY
} > "$R/warm-up.line"
.venv/bin/python -m pytest -m vcan -p no:cacheprovider -q -rs --junitxml="$R/junit.xml" \
    --basetemp="$R/tmp" "$@" \
    > "$R/pytest.txt" 2>&1
echo $? > "$R/rc"
