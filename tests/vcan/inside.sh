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
.venv/bin/python -m pytest -m vcan -p no:cacheprovider -q -rs --junitxml="$R/junit.xml" \
    --basetemp="$R/tmp" "$@" \
    > "$R/pytest.txt" 2>&1
echo $? > "$R/rc"
