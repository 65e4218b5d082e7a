"""One-line mutations of the safety behaviours (issue 12's fifteen, then the following-error
limit's two, two of udp_multicast's kernel filter, two of the feedback checks' order and
count, five of the faults that are not a drive's report, seven of the velocity check, four of
the cia402 SI units, two of the ODrive estimate stream, four of the restart interlock,
three of the emulated ODrive's position control, five after the session's review,
four of the INT32 position's roll-over, one of the emulator's profile sections and one
of the record after the commands, six of the cia402 link's cycle, four of the ODrive
bring-up, two of the emulated CiA 402 power state machine, three of the frame codec's range and
finite checks, two of the configuration schema):
each applied alone must make its tests fail.

    .venv/bin/python scripts/mutations.py [--only N,N] [--list]

Each entry names the behaviour, the file, the exact text it replaces and the tests that must
notice. The tree is copied to a temporary directory once; each mutation is applied there, its
tests run with the copy first on sys.path, and the file is restored before the next one, so
this checkout is never touched. The named tests are first run unmutated and must pass. Exit 1
if any mutation survived or an entry's old text is no longer in its file (after a refactor, a
stale entry is an error, not a pass), 2 if the tests fail without a mutation.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutation:
    behaviour: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]


SAFETY = "tests/test_safety_frames.py"
SIM = "tests/test_sim_safety.py"
UDP = "tests/test_udp_filter.py"
TRIP = "tests/test_trip_on_errors.py"
CYCLE = "tests/test_cia402_cycle.py"
BRING_UP = "tests/test_odrive_bring_up.py"
POWER = "tests/test_cia402_power.py"
CODEC = "tests/test_codec_exact.py"
SCHEMA = "tests/test_schema_exact.py"
MUTATIONS = [
    Mutation("every fault ends with zero current and Enable 0", "sarcd/daemon/core.py",
             "        self._set_state(FAULT)\n        self._disarm()\n",
             "        self._set_state(FAULT)\n        for axis in self.axes:\n"
             "            self.link.command(axis.node, axis.last_current, True)\n",
             (f"{SAFETY}::test_every_frame_from_the_fault_on_is_zero_current_enable_0",
              f"{SIM}::test_every_fault_ends_in_zero_current_enable_0")),
    Mutation("missing feedback holds the last command", "sarcd/daemon/axis.py",
             "                  k & 0xFF, self.last_current)\n"
             "        return self.last_current, False\n",
             "                  k & 0xFF, self.last_current)\n"
             "        return 0.0, False\n",
             (f"{SAFETY}::test_a_missed_feedback_holds_the_last_command_and_pings_no_watchdog",
              f"{SIM}::test_drops_are_held_counted_and_never_feed_the_watchdog")),
    Mutation("Enable 0 at start-up clears a latched drive after a restart",
             "sarcd/link/native.py",
             "then waits for their first feedback.\"\"\"\n        self.disarm()\n",
             "then waits for their first feedback.\"\"\"\n",
             (f"{SAFETY}::test_start_up_enable_0_clears_a_drive_latched_by_an_earlier_run",
              f"{SIM}::test_start_up_enable_0_clears_a_latched_drive")),
    Mutation("a non-finite estimate trips NonFinite", "sarcd/daemon/axis.py",
             "if not (math.isfinite(out.current) and all(map(math.isfinite, est.values()))):",
             "if not math.isfinite(out.current):",
             (f"{SAFETY}::test_a_non_finite_estimate_trips_non_finite",
              f"{SIM}::test_a_non_finite_estimate_trips_non_finite")),
    Mutation("SIGHUP reload keeps the adaptation state", "sarcd/daemon/axis.py",
             "        self.ctrl = config.make_controller(cfg)\n",
             "        self.ctrl = config.make_controller(cfg)\n"
             "        self.law_state = self.ctrl.initial()\n",
             (f"{SAFETY}::test_reload_keeps_the_adaptation_state_on_the_bus",
              f"{SIM}::test_reload_to_the_same_gains_leaves_the_bus_unchanged")),
    Mutation("the bus-load check refuses a rate over max_load_pct", "sarcd/daemon/settings.py",
             "    if load > cfg.bus.max_load_pct:\n",
             "    if load > 100.0:\n",
             (f"{SAFETY}::test_bus_load_check_refuses_just_above_max_load_pct",)),
    Mutation("WATCHDOG=1 only from healthy cycles", "sarcd/daemon/core.py",
             "        if healthy and self.on_healthy_cycle is not None:\n",
             "        if self.on_healthy_cycle is not None:\n",
             (f"{SAFETY}::test_a_missed_feedback_holds_the_last_command_and_pings_no_watchdog",
              f"{SIM}::test_drops_are_held_counted_and_never_feed_the_watchdog")),
    Mutation("Psi^ adapts", "sarcd/control/sarc.py",
             "drive = ar if ar > g.psi_deadzone else 0.0",
             "drive = 0.0",
             ("tests/test_law_exact.py",)),
    Mutation("--stats uses the real CRC-15", "sarcd/inspect/busstats.py",
             "crc ^= 0x4599", "crc ^= 0x4DD9",
             ("tests/test_crc15.py",)),
    Mutation("the trapezoid's acceleration", "sarcd/control/trajectory.py",
             "return 0.5 * p.a_max * u * u, p.a_max * u, p.a_max\n",
             "return 0.5 * p.a_max * u * u, p.a_max * u, -p.a_max\n",
             ("tests/test_trajectory.py",)),
    Mutation("the drive watchdog latches until Enable 0", "drive_emulator/node.py",
             "        if self.state == FAULT:\n            return  # latched: only a disable "
             "clears it\n",
             "",
             ("tests/test_drive_node.py",)),
    Mutation("overruns skip slots, never burst", "sarcd/daemon/loop.py",
             "            nxt = first_future\n", "",
             ("tests/test_loop.py",
              f"{SAFETY}::test_a_stall_skips_slots_and_never_bursts_syncs",
              f"{SIM}::test_a_stall_skips_exactly_its_slots_and_never_bursts")),
    Mutation("stale-counter feedback is ignored", "sarcd/link/native.py",
             '                self.bad_frames["stale_counter"] += 1\n'
             "                return None\n",
             '                self.bad_frames["stale_counter"] += 1\n',
             (f"{SAFETY}::test_answers_a_cycle_late_are_stale_and_never_used",
              f"{SIM}::test_every_fault_ends_in_zero_current_enable_0")),
    Mutation("the adaptation sign ((B+k)^ update)", "sarcd/control/sarc.py",
             "Bk -= dt * (o1[1] * v * r", "Bk += dt * (o1[1] * v * r",
             ("tests/test_control.py",)),
    Mutation("FeedbackLost after max_missed_feedback misses", "sarcd/daemon/axis.py",
             "        if n >= self.max_missed:\n", "        if n > self.max_missed:\n",
             (f"{SAFETY}::test_feedback_lost_after_exactly_max_missed_with_the_command_held",
              f"{SIM}::test_feedback_lost_after_exactly_max_missed_with_the_command_held")),
    Mutation("only a usable sample resets the count of cycles without one",
             "sarcd/daemon/axis.py",
             '            self.consecutive_bad += 1\n',
             '            self.consecutive_bad += 1\n            self.consecutive_missed = 0\n',
             ("tests/test_axis_exact.py::test_misses_and_implausible_samples_taking_turns_"
              "still_trip",)),
    Mutation("a fault bit trips before the plausibility test", "sarcd/daemon/axis.py",
             "        if sample.fault is not None:\n"
             "            raise AxisFaultError(*sample.fault)\n"
             "        if not self.plausible(k, sample):\n",
             "        if not self.plausible(k, sample):\n",
             ("tests/test_axis_exact.py::test_a_fault_bit_trips_at_once_even_on_an_implausible_"
              "sample",)),
    Mutation("FollowingError: a position beyond max_following_error from the reference",
             "sarcd/daemon/axis.py",
             "        if abs(sample.q - ref.q) > limit:\n", "        if abs(sample.q) > limit:\n",
             ("tests/test_axis_exact.py::test_a_position_at_the_limit_from_the_reference_is_"
              "followed_and_past_it_trips",)),
    Mutation("FollowingError is judged on every law step", "sarcd/daemon/axis.py",
             "        if abs(sample.q - ref.q) > limit:\n",
             "        if abs(sample.q - ref.q) > limit and self.consecutive_bad:\n",
             ("tests/test_axis_exact.py::test_a_stuck_offset_the_step_test_comes_to_accept_trips_"
              "following_error",
              f"{SIM}::test_a_stuck_offset_within_reach_trips_following_error_before_the_law_"
              "acts_on_it")),
    # The kernel filter on udp_multicast must never lose a frame python-can's checks keep.
    Mutation("udp_multicast's kernel filter keeps every frame of our IDs",
             "sarcd/host/udp_filter.py", "            p.keep_if(i)\n",
             "            p.keep_if(i + 1)\n",
             (f"{UDP}::test_only_our_ids_from_others_reach_the_socket",
              f"{UDP}::test_recv_returns_what_python_can_s_filters_keep")),
    Mutation("udp_multicast's kernel filter passes up what it cannot read",
             "sarcd/host/udp_filter.py",
             "        p.op(LD | W | ABS, at)\n        p.keep_unless(_word(key))\n",
             "        p.op(LD | W | ABS, at)\n",
             (f"{UDP}::test_only_our_ids_from_others_reach_the_socket",)),
    # Faults that are not a drive's report (tests/test_trip_on_errors.py).
    Mutation("any exception in the cycle trips every axis to zero", "sarcd/daemon/core.py",
             "        except Exception as exc:  # a LinkError from the cycle, python-can's, or a "
             "bug\n",
             "        except LinkError as exc:  # a LinkError from the cycle, python-can's, or a "
             "bug\n",
             (f"{TRIP}::test_an_exception_in_the_cycle_trips_every_axis_to_zero",)),
    Mutation("an exception from the bring-up disarms and trips", "sarcd/daemon/core.py",
             "        except Exception as exc:  # a refusal during bring-up is the drive's fault\n",
             "        except LinkError as exc:  # a refusal during bring-up is the drive's fault\n",
             (f"{TRIP}::test_an_exception_from_the_bring_up_disarms_and_trips",)),
    Mutation("commands unsent max_missed_feedback cycles in a row trip", "sarcd/daemon/core.py",
             "            if self._unsent_cycles >= self.cfg.loop.max_missed_feedback:\n",
             "            if self._unsent_cycles > 10 * self.cfg.loop.max_missed_feedback:\n",
             (f"{TRIP}::test_commands_not_sent_max_missed_cycles_in_a_row_trip_bus_error",)),
    Mutation("a disarm whose frames fail is sent again", "sarcd/daemon/core.py",
             "        for attempt in range(DISARM_TRIES):\n", "        for attempt in range(1):\n",
             (f"{TRIP}::test_a_disarm_that_fails_is_tried_again",)),
    Mutation("a disarm that never goes out ends the run in a fault", "sarcd/daemon/core.py",
             "        if not self._disarm() and self.state != FAULT:\n",
             "        if not self._disarm() and False:\n",
             (f"{TRIP}::test_a_disarm_that_never_goes_out_ends_the_run_in_a_fault",)),
    Mutation("a velocity that disagrees with the position trips BadFeedback",
             "sarcd/daemon/axis.py",
             "        if wrong:\n            raise AxisFaultError(\"BadFeedback\", wrong)\n",
             "        if wrong:\n            self.warn(\"velocity\", wrong)\n",
             ("tests/test_velocity_check.py::test_a_velocity_of_the_wrong_sign_or_unit_trips_bad_"
              "feedback",)),
    Mutation("a missed sample starts the velocity window again",
             "sarcd/daemon/velocity_check.py",
             "        if self._start is None or last is None or k != last[0] + 1:\n",
             "        if self._start is None or last is None:\n",
             ("tests/test_axis_exact.py::test_a_missed_sample_starts_the_window_and_the_count_"
              "again",)),
    Mutation("only adjacent bad windows trip the velocity check (a good or an unjudged window "
             "ends their run)", "sarcd/daemon/velocity_check.py",
             "        if not bad:\n            self.bad_windows = 0\n            return None\n",
             "        if not bad:\n            return None\n",
             ("tests/test_axis_exact.py::test_a_good_window_between_bad_ones_ends_their_run",
              "tests/test_axis_exact.py::test_a_window_not_judged_between_bad_ones_ends_their_"
              "run")),
    Mutation("a window whose velocity changes a lot is not judged (a lagging estimate)",
             "sarcd/daemon/velocity_check.py",
             "            if 2 * MAX_LAG_S * abs(change) > abs(travel):\n"
             "                return False  # a healthy lag could move it by half\n", "",
             ("tests/test_axis_exact.py::test_the_lag_rule_leaves_out_a_window_whose_lag_bound_"
              "passes_its_travel",)),
    Mutation("a window that goes back and forth is not judged", "sarcd/daemon/velocity_check.py",
             "        if path > MAX_PATH_OVER_TRAVEL * abs(travel) + self.path_slack:\n",
             "        if False:\n",
             ("tests/test_axis_exact.py::test_a_fast_oscillation_with_a_lagging_estimate_never_"
              "trips",)),
    Mutation("a velocity 5x too large on an axis that barely moves is bad",
             "sarcd/daemon/velocity_check.py",
             "        return abs(integral) > RATIO_MAX * (abs(travel) + 2 * self.count)\n",
             "        return False\n",
             ("tests/test_velocity_check.py::test_a_velocity_of_the_wrong_sign_or_unit_trips_bad_"
              "feedback",
              "tests/test_axis_exact.py::test_a_window_that_barely_moves_is_bad_when_its_velocity_"
              "says_it_moved_5x_more")),
    Mutation("a non-finite sample is implausible", "sarcd/daemon/axis.py",
             "        if not (abs(sample.qdot) <= vmax and math.isfinite(sample.q)):",
             "        if abs(sample.qdot) > vmax:",
             ("tests/test_axis_exact.py::test_a_non_finite_sample_is_implausible",)),
    Mutation("a cia402 drive's velocity is converted from its SI unit (0x60A9)",
             "sarcd/link/cia402.py",
             "            else vel * node.velocity_unit.scale\n",
             "            else vel * 2.0 * math.pi / node.counts_per_rev\n",
             ("tests/test_cia402_units.py::test_the_link_reads_the_units_and_the_samples_agree_"
              "with_the_plant",
              "tests/test_link_daemon.py::test_the_daemon_tracks_a_cia402_drive_that_reports_in_"
              "si_units")),
    Mutation("a cia402 drive's position is converted from its SI unit (0x60A8)",
             "sarcd/link/cia402.py",
             "            else pos * node.position_unit.scale\n",
             "            else position_from_counts(pos, node.counts_per_rev)\n",
             ("tests/test_cia402_units.py::test_the_link_reads_the_units_and_the_samples_agree_"
              "with_the_plant",
              "tests/test_link_daemon.py::test_the_daemon_tracks_a_cia402_drive_that_reports_in_"
              "si_units")),
    Mutation("only an absent SI unit object means increments", "sarcd/link/cia402.py",
             "            if exc.code in (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX):\n",
             "            if True:\n",
             ("tests/test_cia402_units.py::test_an_sdo_abort_other_than_no_object_stops_the_"
              "bring_up",)),
    Mutation("a unit the link cannot decode stops the bring-up", "sarcd/link/cia402.py",
             "        except UnitError as exc:\n            raise LinkError(",
             "        except UnitError as exc:\n            return None\n"
             "            raise LinkError(",
             ("tests/test_cia402_units.py::test_a_unit_the_link_cannot_convert_stops_the_"
              "bring_up",)),
    Mutation("an ODrive whose estimates come slower than encoder_ms is refused at bring-up",
             "sarcd/link/odrive.py",
             "            if interval > STREAM_SLACK * self.cfg.encoder_ms * 1e-3:\n",
             "            if False:\n",
             ("tests/test_odrive_link.py::test_bring_up_refuses_a_stream_slower_than_encoder_ms_"
              "naming_the_drive_setting",)),
    Mutation("an ODrive with no estimate stream is refused at bring-up", "sarcd/link/odrive.py",
             "            if now >= deadline:\n                n = short[0]\n",
             "            if now >= deadline:\n                break\n"
             "                n = short[0]\n",
             ("tests/test_odrive_link.py::test_bring_up_with_no_stream_names_the_setting_that_is_"
              "off",)),
    Mutation("a trip keeps the restart interlock engaged", "sarcd/cli/daemon.py",
             "        if rc == EXIT_OK:\n            interlock.stopped()\n",
             "        if True:\n            interlock.stopped()\n",
             ("tests/test_restart_interlock.py::test_a_trip_keeps_the_interlock_and_the_next_"
              "start_touches_no_drive",)),
    Mutation("an engaged interlock refuses the start", "sarcd/cli/daemon.py",
             "        interlock.check()\n", "",
             ("tests/test_restart_interlock.py::test_a_crash_leaves_the_running_record_and_"
              "blocks_the_next_start",)),
    Mutation("the interlock is written before the run, so a crash leaves it",
             "sarcd/cli/daemon.py",
             "            interlock.engage(\"running\", channel=cfg.bus.channel)\n", "",
             ("tests/test_restart_interlock.py::test_a_crash_leaves_the_running_record_and_"
              "blocks_the_next_start",)),
    Mutation("an unreadable interlock file still engages", "sarcd/daemon/interlock.py",
             "        except json.JSONDecodeError:\n"
             "            return {\"unreadable\": text[:200]}\n",
             "        except json.JSONDecodeError:\n            return None\n",
             ("tests/test_restart_interlock.py::test_an_unreadable_file_still_engages_and_can_be_"
              "cleared",)),
    Mutation("an ODrive armed in position control holds where it is",
             "drive_emulator/odrive_state.py",
             "            self.input_pos, self.vel_integrator, self.torque = pos, 0.0, 0.0\n",
             "            self.vel_integrator, self.torque = 0.0, 0.0\n",
             ("tests/test_odrive_state.py::test_boots_idle_in_position_control_and_arms_there_"
              "holding_its_position",
              "tests/test_odrive_state.py::test_arming_again_resets_the_loop_and_idle_asks_no_"
              "torque")),
    Mutation("the ODrive's velocity integrator does not wind up at the torque limit",
             "drive_emulator/odrive_state.py",
             "            self.vel_integrator *= 0.99  # the firmware's anti-windup\n",
             "            self.vel_integrator += self.vel_integrator_gain * dt * v_err\n",
             ("tests/test_odrive_state.py::test_at_the_torque_limit_the_integrator_decays_"
              "instead_of_winding_up",)),
    Mutation("another host's position or velocity set-point on our ODrive is a conflict",
             "sarcd/link/odrive.py",
             "CONTROL_FRAMES = (\"Set_Input_Torque\", \"Set_Axis_State\", \"Set_Controller_Mode\", "
             "\"Set_Input_Pos\",\n                  \"Set_Input_Vel\")\n",
             "CONTROL_FRAMES = (\"Set_Input_Torque\", \"Set_Axis_State\", "
             "\"Set_Controller_Mode\")\n",
             ("tests/test_odrive_link.py::test_another_hosts_control_frame_on_our_node_is_a_"
              "conflict",)),
    Mutation("a run holds the interlock's lock: a second run on the file is refused",
             "sarcd/cli/daemon.py",
             "        interlock.acquire()  # another run on this file (or a clear) is refused from "
             "here\n", "        pass\n",
             ("tests/test_restart_interlock.py::test_a_second_run_or_a_clear_is_refused_while_a_"
              "run_holds_the_interlock",)),
    Mutation("an orderly end passes the next start only within the same boot",
             "sarcd/daemon/interlock.py",
             "                record.get(\"boot_id\") == boot_id():\n", "                True:\n",
             ("tests/test_restart_interlock.py::test_after_an_orderly_end_a_start_passes_in_this_"
              "boot_and_not_after_a_reboot",)),
    Mutation("an ODrive bring-up frame that could not be sent stops the bring-up",
             "sarcd/link/odrive.py", "            if self.send_errors > failed:\n",
             "            if False:\n",
             ("tests/test_odrive_link.py::test_a_bring_up_frame_that_could_not_be_sent_stops_the_"
              "bring_up_before_arming",)),
    Mutation("a cia402 gear ratio other than 1:1 is refused", "sarcd/link/cia402.py",
             "        if gear is not None and (gear[0] != gear[1] or gear[0] == 0):\n",
             "        if False:\n",
             ("tests/test_cia402_units.py::test_the_factor_group_must_leave_the_motor_shaft_as_"
              "it_is",)),
    Mutation("a cia402 feed constant other than one revolution is refused",
             "sarcd/link/cia402.py",
             "        if feed[1] == 0 or not math.isclose(feed[0] / feed[1], one_rev, "
             "rel_tol=1e-9):\n", "        if False:\n",
             ("tests/test_cia402_units.py::test_the_factor_group_must_leave_the_motor_shaft_as_"
              "it_is",)),
    Mutation("the native link extends Position across its INT32 roll-over",
             "sarcd/link/native.py",
             "        count = self._unwrap[node](int(fb[\"Position\"]))\n",
             "        count = int(fb[\"Position\"])\n",
             ("tests/test_position_wrap.py::test_the_native_axis_tracks_across_the_roll_over_as_"
              "without_it",)),
    Mutation("the cia402 link extends 0x6064 across its INT32 roll-over", "sarcd/link/cia402.py",
             "        pos = node.unwrap(pos)\n", "",
             ("tests/test_position_wrap.py::test_the_cia402_axis_reads_across_the_roll_over",)),
    Mutation("the extension takes the nearest count, not the raw step", "sarcd/plant/encoder.py",
             "        step = wrap_int32(raw - last)\n",
             "        step = raw - last\n",
             ("tests/test_encoder.py::test_the_count_is_extended_across_the_roll_over_both_ways",
              "tests/test_position_wrap.py::test_the_native_axis_tracks_across_the_roll_over_as_"
              "without_it")),
    Mutation("the emulator refuses the native drive's sections under another profile",
             "drive_emulator/config.py",
             "        if self.profile.kind != \"native\":\n", "        if False:\n",
             ("tests/test_link_config.py::test_emulator_refuses_what_the_profile_would_ignore",)),
    Mutation("a half-span glitch is refused as motion and kept from the reference",
             "sarcd/plant/encoder.py",
             "        if abs(step) > self.GARBAGE:\n            return self._total + step\n", "",
             ("tests/test_encoder.py::test_a_half_span_glitch_is_no_motion_and_no_new_reference",
              "tests/test_position_wrap.py::test_a_top_bit_glitch_is_one_refused_sample_not_a_"
              "trip")),
    Mutation("a cycle that tripped records no row for the command it did not send",
             "sarcd/daemon/core.py", "            axis.book(sent=self.state != FAULT)\n",
             "            axis.book()\n",
             ("tests/test_daemon_simtime.py::test_a_cycle_that_trips_records_no_row_for_a_command_"
              "it_never_sent",)),
    Mutation("an armed ODrive is enabled only in closed loop and with no axis error",
             "sarcd/link/odrive.py",
             "enabled = s.state == CLOSED_LOOP_CONTROL and s.error == 0",
             "enabled = s.state == CLOSED_LOOP_CONTROL or s.error == 0",
             ("tests/test_odrive_link.py::test_an_armed_drive_out_of_closed_loop_or_with_an_"
              "error_is_a_fault",)),
    Mutation("the ODrive link's collect never waits without a bound on a silent drive",
             "sarcd/link/odrive.py", "            self._receive(max(0.0, left))\n",
             "            self._receive(None)\n",
             ("tests/test_odrive_link.py::test_a_silent_drive_gives_no_sample_and_the_collect_"
              "ends_at_its_deadline",)),
    Mutation("the ODrive's velocity is converted from turns/s",
             "sarcd/link/odrive.py", "qdot=vel * TURN", "qdot=vel / TURN",
             ("tests/test_odrive_link.py::test_the_estimates_are_turns_and_turns_per_second_in_"
              "rad",)),
    Mutation("a failed ODrive disarm moves the send-error count (the daemon's cue to resend)",
             "sarcd/link/odrive.py",
             "                    self.send_errors += 1\n                    log.exception(",
             "                    self.send_errors = 1\n                    log.exception(",
             ("tests/test_odrive_link.py::test_a_disarm_that_fails_counts_each_frame_after_"
              "earlier_errors_and_goes_on",)),
    Mutation("an ODrive estimate with a non-finite position or velocity is no sample",
             "sarcd/link/odrive.py", "math.isfinite(pos) and math.isfinite(vel)",
             "math.isfinite(pos) or math.isfinite(vel)",
             ("tests/test_odrive_link.py::test_frames_that_are_no_reading_are_counted_and_give_"
              "no_sample",)),
    Mutation("a cia402 PDO queued when the SYNC goes out is late, never this cycle's",
             "sarcd/link/cia402.py", "            self._handle(msg, fresh=False)\n",
             "            self._handle(msg, fresh=True)\n",
             (f"{CYCLE}::test_what_is_queued_when_the_sync_goes_out_is_late_and_no_sample",)),
    Mutation("a cia402 cycle forgets the last cycle's PDOs", "sarcd/link/cia402.py",
             "            node.tpdo1 = node.tpdo2 = None\n", "            pass\n",
             (f"{CYCLE}::test_a_new_cycle_forgets_the_last_cycles_pdos",)),
    Mutation("a cia402 drive is enabled only when it follows the target (statusword bit 12)",
             "sarcd/link/cia402.py",
             'enabled = state == "OPERATION ENABLED" and bool(sw & SW_FOLLOWING)',
             'enabled = state == "OPERATION ENABLED"',
             (f"{CYCLE}::test_enabled_is_operation_enabled_and_following_and_else_says_why",)),
    Mutation("an EMCY error reset keeps the fault while the generic error bit stands",
             "sarcd/link/cia402.py", "            if code or not data[2] & ERROR_REGISTER_GENERIC:",
             "            if True:",
             (f"{CYCLE}::test_an_error_reset_clears_the_emcy_unless_the_generic_error_bit_"
              "stands",)),
    Mutation("another master's RPDO on a cia402 node is a conflict", "sarcd/link/cia402.py",
             '        elif kind == "rpdo":', "        elif False:",
             (f"{CYCLE}::test_another_masters_sync_or_rpdo_is_a_conflict_fresh_or_queued",)),
    Mutation("the cia402 disarm sends zero torque before the stop", "sarcd/link/cia402.py",
             "            for cw in (None, stop):", "            for cw in (stop,):",
             (f"{CYCLE}::test_disarm_zeroes_the_torque_then_stops_each_with_a_sync_then_pre_"
              "operational",)),
    Mutation("an ODrive bring-up arms only on a heartbeat sent after its request",
             "sarcd/link/odrive.py",
             "fresh = s.hb_t is not None and s.hb_t > t_request",
             "fresh = s.hb_t is not None",
             (f"{BRING_UP}::test_a_closed_loop_heartbeat_from_before_the_request_does_not_arm",)),
    Mutation("an axis error that Clear_Errors left stops the ODrive bring-up",
             "sarcd/link/odrive.py", "if s.error and s.hb_count - hb0[n] >= 2:", "if False:",
             (f"{BRING_UP}::test_an_axis_error_that_clear_errors_leaves_fails_at_the_second_"
              "heartbeat_after_it",)),
    Mutation("the ODrive bring-up feeds the watchdog while it waits", "sarcd/link/odrive.py",
             "        if now >= next_feed:\n            for m in self.nodes:",
             "        if False:\n            for m in self.nodes:",
             (f"{BRING_UP}::test_a_drive_that_ignores_the_request_times_out_naming_its_state_"
              "and_is_fed_meanwhile",)),
    Mutation("the ODrive stream is measured only after closed loop", "sarcd/link/odrive.py",
             "            s.arrivals.clear()\n", "            pass\n",
             (f"{BRING_UP}::test_a_stream_that_stops_is_refused_with_its_count_in_a_budget_of_"
              "its_own",)),
    Mutation("the emulated CiA 402 drive leaves Fault only on the fault-reset bit's rising edge",
             "drive_emulator/cia402_power.py",
             "rising_reset = bool(cw & CW_FAULT_RESET) and not self.last_cw & CW_FAULT_RESET",
             "rising_reset = bool(cw & CW_FAULT_RESET)",
             (f"{POWER}::test_fault_reset_is_the_rising_edge_of_bit_7",)),
    Mutation("the emulated CiA 402 drive applies torque only in Operation enabled",
             "drive_emulator/cia402_power.py", "return self.state is S.OPERATION_ENABLED",
             "return self.state in POWERED",
             (f"{POWER}::test_every_command_in_every_operating_state",)),
    Mutation("a checked frame refuses a value outside its DBC range", "sarcd/frames/codec.py",
             '                if checked and not lo <= v <= hi:\n                    raise '
             'FrameError("encode"',
             '                if False:\n                    raise FrameError("encode"',
             (f"{CODEC}::test_checked_refuses_outside_the_dbc_range_even_where_the_bits_would_"
              "fit", "tests/test_protocol.py::test_encode_rejects_nan_and_out_of_range")),
    Mutation("a non-finite value is never encoded", "sarcd/frames/codec.py",
             "if not math.isfinite(v):", "if False:",
             (f"{CODEC}::test_unchecked_an_unscaled_integer_must_be_exact_and_a_scaled_one_is_"
              "rounded", "tests/test_odrive_protocol.py::test_a_feed_forward_is_rounded_to_its_"
              "step")),
    Mutation("a received frame outside its DBC range is refused", "sarcd/frames/codec.py",
             '            if checked and not lo <= v <= hi:\n                raise '
             'FrameError("out_of_range"',
             '            if False:\n                raise FrameError("out_of_range"',
             (f"{CODEC}::test_checked_decode_refuses_one_step_past_either_end",
              "tests/test_protocol.py::test_bad_frames_are_classified")),
    Mutation("a configuration bound 'greater than' refuses its own value", "sarcd/schema.py",
             '("gt", lambda v, b: v > b, "greater than")',
             '("gt", lambda v, b: v >= b, "greater than")',
             (f"{SCHEMA}::test_each_refusal_names_the_file_the_key_and_the_rule",)),
    Mutation("an unknown configuration key is refused, never ignored", "sarcd/schema.py",
             "        if name not in fields:\n", "        if False:\n",
             (f"{SCHEMA}::test_each_refusal_names_the_file_the_key_and_the_rule",
              "tests/test_scenario_config.py")),
]


def copy_tree(dest: Path) -> None:
    """The checkout's files as they are now (committed or not), without ignored ones."""
    names = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, names):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def run_tests(tree: Path, tests: tuple[str, ...]) -> tuple[bool, float, str]:
    """True if the tests passed (the mutant survived)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        *tests], cwd=tree, env=env, capture_output=True, text=True, timeout=900)
    failed: list[str] = []  # each failing test once, without its parameters
    for ln in p.stdout.splitlines():
        if ln.startswith(("FAILED ", "ERROR tests/")):
            name = ln.split()[1].split("[")[0].removeprefix("tests/")
            if name not in failed:
                failed.append(name)
    if p.returncode and not failed:  # not a test's failure: a name not found, an import
        lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
        failed = lines[-1:]
    return p.returncode == 0, time.monotonic() - t0, ", ".join(failed)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated entry numbers (1-based)")
    ap.add_argument("--list", action="store_true", help="print the entries and exit")
    args = ap.parse_args(argv)
    chosen = [int(n) for n in args.only.split(",")] if args.only else \
        list(range(1, len(MUTATIONS) + 1))
    if args.list:
        for n in chosen:
            m = MUTATIONS[n - 1]
            print(f"{n:2d}. {m.behaviour} ({m.file}): {', '.join(m.tests)}")
        return 0
    bad = 0
    with tempfile.TemporaryDirectory(prefix="sarcd-mutations-") as tmp:
        tree = Path(tmp)
        copy_tree(tree)
        probe = subprocess.run([sys.executable, "-c", "import sarcd; print(sarcd.__file__)"],
                               cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                               capture_output=True, text=True, check=True).stdout.strip()
        if not probe.startswith(str(tree)):
            print(f"the copy is not what gets imported ({probe})", file=sys.stderr)
            return 2
        # A mutant counts as caught only if its tests pass without it.
        baseline = tuple(dict.fromkeys(t for n in chosen for t in MUTATIONS[n - 1].tests))
        passed, secs, why = run_tests(tree, baseline)
        if not passed:
            print(f"the tests fail without any mutation ({secs:.0f} s): {why}", file=sys.stderr)
            return 2
        print(f"baseline: the named tests pass unmutated ({secs:.0f} s)", flush=True)
        for n in chosen:
            m = MUTATIONS[n - 1]
            path = tree / m.file
            original = path.read_text()
            hits = original.count(m.old)
            if hits != 1:
                print(f"{n:2d}. STALE     {m.behaviour}: old text found {hits} times in {m.file}")
                bad += 1
                continue
            try:
                path.write_text(original.replace(m.old, m.new))
                survived, secs, why = run_tests(tree, m.tests)
            finally:
                path.write_text(original)
            verdict = "SURVIVED" if survived else "caught  "
            bad += survived
            what = f"caught by {why}" if why else f"tests passed: {', '.join(m.tests)}"
            print(f"{n:2d}. {verdict}  {m.behaviour} ({m.file}; {secs:.0f} s): {what}",
                  flush=True)
    print(f"{len(chosen) - bad}/{len(chosen)} caught")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
