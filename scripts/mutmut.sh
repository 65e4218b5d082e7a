#!/usr/bin/env bash
# Mutation testing of the safety-critical code with mutmut 3 ([tool.mutmut] in pyproject.toml):
# the daemon's cycle, safety state machine, reload and configuration checks; the scheduler's
# deadlines; the SARC and PD steps; the drive node's commands, watchdog and latches;
# udp_multicast's kernel filter program; the cia402 SI units; the emulated ODrive's axis logic;
# the position's INT32 roll-over and its extension; the axis's bookkeeping after the commands;
# the restart interlock's record and lock; the ODrive link's cycle and bring-up, the cia402
# link's cycle; the emulated CiA 402 drive's power state machine; the frame codecs; the
# reference trajectories; the emulator's fault injections; the configuration schema and loaders;
# the emulated ODrive's frames; the emulated CiA 402 drive's NMT, SDO hooks, PDOs and timers;
# sarcdump's decoding in each profile's ID scheme.
# Judged by the deterministic tests only (simulated-time rig, law, scheduler, drive node, axis
# logic, unit decoding; the filter over loopback in-process). Prints the
# score and every surviving mutant with its diff ("not checked": not run yet). Not in CI: on this
# shared machine it runs 6-120 mutants a minute, about 4500 in all (the ODrive link's cycle's 329
# took 33 min, its bring-up's 308 4.6 min, the cia402 link's cycle's 546 4.5 min, the frame
# codecs' 469 6 min, the configuration's 693 7 min, the emulated ODrive's 473 25 min, the
# emulated CiA 402 drive's 945 7 min).
#
#   bash scripts/mutmut.sh            # the selection below
#   bash scripts/mutmut.sh 'sarcd.daemon.loop.*'   # or any mutmut name globs
#   bash scripts/mutmut.sh --report [globs]   # the score and survivors of the last runs, no run
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/mutmut ] || .venv/bin/pip install -q -e '.[test,mutation]'
SELECTION=(
  'sarcd.daemon.settings.x_bus_load_pct__*' 'sarcd.daemon.settings.x_check__*'
  'sarcd.daemon.settings.x_reload_changes__*'
  'sarcd.daemon.core.xǁDaemonǁapply_reload__*' 'sarcd.daemon.core.xǁDaemonǁtrip__*'
  'sarcd.daemon.core.xǁDaemonǁcycle__*' 'sarcd.daemon.core.xǁDaemonǁrun__*'
  'sarcd.daemon.core.xǁDaemonǁ_request__*' 'sarcd.daemon.core.xǁDaemonǁ_update__*'
  'sarcd.daemon.core.xǁDaemonǁshutdown__*' 'sarcd.daemon.core.xǁDaemonǁ_trip_on__*'
  'sarcd.daemon.core.xǁDaemonǁ_disarm__*'
  'sarcd.daemon.core.xǁDaemonǁsend_status__*' 'sarcd.daemon.core.xǁDaemonǁ_set_state__*'
  'sarcd.daemon.axis.xǁAxisǁ__init____*'
  'sarcd.daemon.axis.xǁAxisǁupdate__*' 'sarcd.daemon.axis.xǁAxisǁplausible__*'
  'sarcd.daemon.axis.xǁAxisǁ_unusable__*'
  'sarcd.daemon.axis.xǁAxisǁreconfigure__*' 'sarcd.daemon.axis.xǁAxisǁsummary__*'
  'sarcd.link.native.xǁNativeLinkǁcollect__*' 'sarcd.link.native.xǁNativeLinkǁ_classify__*'
  'sarcd.link.native.xǁNativeLinkǁ_sample__*' 'sarcd.link.native.xǁNativeLinkǁ_send__*'
  'sarcd.link.native.xǁNativeLinkǁcommand__*' 'sarcd.link.native.xǁNativeLinkǁdisarm__*'
  'sarcd.link.native.xǁNativeLinkǁarm__*' 'sarcd.link.native.xǁNativeLinkǁstart_cycle__*'
  'sarcd.link.native.xǁNativeLinkǁ_receive__*'
  'sarcd.link.native.xǁNativeLinkǁheartbeat__*' 'sarcd.link.native.xǁNativeLinkǁframes__*'
  'sarcd.link.native.x_native_frames__*'
  'sarcd.daemon.loop.xǁDeadlinesǁ*' 'sarcd.daemon.loop.xǁRateLimitedLogǁwarn__*'
  'sarcd.control.sarc.xǁSarcControllerǁstep__*' 'sarcd.control.pd.xǁPDControllerǁstep__*'
  'drive_emulator.node.xǁDriveNodeǁhandle__*' 'drive_emulator.node.xǁDriveNodeǁon_command__*'
  'drive_emulator.node.xǁDriveNodeǁtrip__*' 'drive_emulator.node.xǁDriveNodeǁtick__*'
  'drive_emulator.node.xǁDriveNodeǁoutput_current__*'
  'drive_emulator.node.xǁDriveNodeǁsend_feedback__*'
  'drive_emulator.node.xǁDriveNodeǁadvance_to__*'
  'drive_emulator.node.xǁDriveNodeǁflush_delayed__*'
  'drive_emulator.node.xǁDriveNodeǁpre_advance_at__*' 'drive_emulator.node.xǁDriveNodeǁnext_wake__*'
  'drive_emulator.node.xǁDriveNodeǁrun__*'
  'sarcd.daemon.loop.xǁHistogramǁ*'
  'drive_emulator.plant_clock.xǁPlantClockǁ*'
  'sarcd.host.udp_filter.*' 'sarcd.daemon.velocity_check.*' 'sarcd.link.cia402_units.*'
  'drive_emulator.odrive_state.*'
  'sarcd.plant.encoder.x_wrap_int32__*' 'sarcd.plant.encoder.xǁCountUnwrapǁ*'
  'sarcd.daemon.axis.xǁAxisǁbook__*' 'sarcd.daemon.interlock.*'
  # the ODrive link: its cycle, its bring-up and the stream check
  'sarcd.link.odrive.xǁODriveLinkǁcollect__*' 'sarcd.link.odrive.xǁODriveLinkǁ_fresh__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_check_heartbeats__*' 'sarcd.link.odrive.xǁODriveLinkǁ_coarse__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_handle__*' 'sarcd.link.odrive.xǁODriveLinkǁcommand__*'
  'sarcd.link.odrive.xǁODriveLinkǁdisarm__*' 'sarcd.link.odrive.xǁODriveLinkǁstart_cycle__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_receive__*' 'sarcd.link.odrive.xǁODriveLinkǁ_arrival__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_recv__*' 'sarcd.link.odrive.xǁODriveLinkǁ_request__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_send__*' 'sarcd.link.odrive.xǁODriveLinkǁ_put__*'
  'sarcd.link.odrive.xǁODriveLinkǁarm__*' 'sarcd.link.odrive.xǁODriveLinkǁ_fed_wait__*'
  'sarcd.link.odrive.xǁODriveLinkǁ_check_stream__*'
  # the cia402 link's cycle (its bring-up is python-canopen's SDO and NMT, on threads)
  'sarcd.link.cia402.xǁCia402Linkǁframes__*' 'sarcd.link.cia402.xǁCia402Linkǁ_send__*'
  'sarcd.link.cia402.xǁCia402Linkǁ_send_heartbeat__*' 'sarcd.link.cia402.xǁCia402Linkǁstart_cycle__*'
  'sarcd.link.cia402.xǁCia402Linkǁ_recv__*' 'sarcd.link.cia402.xǁCia402Linkǁcollect__*'
  'sarcd.link.cia402.xǁCia402Linkǁ_handle__*' 'sarcd.link.cia402.xǁCia402Linkǁ_sample__*'
  'sarcd.link.cia402.xǁCia402Linkǁcommand__*' 'sarcd.link.cia402.xǁCia402Linkǁdisarm__*'
  'sarcd.link.cia402.x_state_name__*'
  # the emulated CiA 402 drive's power state machine (what python-canopen's master sees)
  'drive_emulator.cia402_power.*'
  # the frame codecs: sarcd's DBC, ODrive's DBC, the CANopen PDOs
  'sarcd.frames.codec.*' 'sarcd.frames.native.*' 'sarcd.frames.odrive.*' 'sarcd.link.pdo_codec.*'
  # the reference trajectories and the emulator's fault injections
  'sarcd.control.trajectory.*' 'drive_emulator.faults.*'
  # the configuration schema and loaders
  'sarcd.schema.*' 'sarcd.config.*' 'drive_emulator.config.*'
  # the emulated ODrive axis: its commands, schedules, payloads and serving loop
  'drive_emulator.odrive.*'
  # the emulated CiA 402 drive: NMT, the SDO hooks, PDOs, EMCY and its timers
  'drive_emulator.cia402.*'
  # sarcdump's decoding in each profile's ID scheme
  'sarcd.frames.cia402.*' 'sarcd.inspect.decode.*' 'sarcd.inspect.profiles.*'
)
report_only=0
if [ "${1:-}" = --report ]; then report_only=1; shift; fi
[ $# -gt 0 ] && SELECTION=("$@")
mkdir -p mutants
start=$(date +%s)
[ $report_only = 1 ] || .venv/bin/mutmut run --max-children 2 "${SELECTION[@]}" > mutants/run.log 2>&1 || true
.venv/bin/python - "$(( $(date +%s) - start ))" "${SELECTION[@]}" <<'PY'
import fnmatch, subprocess, sys
secs, globs = sys.argv[1], sys.argv[2:]
out = subprocess.run([".venv/bin/mutmut", "results", "--all", "true"], capture_output=True,
                     text=True, check=True).stdout
rows = [ln.strip().rsplit(": ", 1) for ln in out.splitlines() if ": " in ln]
rows = [(n, s) for n, s in rows if any(fnmatch.fnmatch(n, g) for g in globs)]
by = {}
for n, s in rows:
    by.setdefault(s, []).append(n)
killed = len(by.get("killed", []))
run = len(rows) - len(by.get("not checked", []))
print(f"{len(rows)} mutants, {run} run, in {secs} s: " +
      ", ".join(f"{k} {len(v)}" for k, v in sorted(by.items())))
print(f"score: {killed}/{run} killed = {100 * killed / max(run, 1):.1f} % of those run")
for s, names in sorted(by.items()):
    if s in ("killed", "not checked"):
        continue
    for n in names:
        diff = subprocess.run([".venv/bin/mutmut", "show", n], capture_output=True, text=True).stdout
        body = [ln for ln in diff.splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---")]
        print(f"\n{s}: {n}\n  " + "\n  ".join(body))
PY
