#!/usr/bin/env bash
# Applies each known wrong-model mutation to a copy of the working tree's file, runs the
# test meant to catch it, restores the file, and says whether the suite caught it.
# Usage: bash scripts/check_mutations.sh    (about 4 min; exits 1 if any mutation survives)
set -uo pipefail
cd "$(dirname "$0")/.."
survived=0
mutate() {   # file old new pytest-args...
    local f=$1 old=$2 new=$3; shift 3
    cp "$f" "$f.mutbak"
    python3 - "$f" "$old" "$new" <<'PY' || { mv "$f.mutbak" "$f"; echo "cannot apply to $f"; survived=1; return; }
import sys
f, old, new = sys.argv[1:4]
s = open(f).read()
assert old in s, f"mutation target not found in {f}"
open(f, "w").write(s.replace(old, new, 1))
PY
    if python3 -m pytest -q -x -p no:cacheprovider -n 0 "$@" >/dev/null 2>&1; then
        echo "SURVIVED: $f: $new"; survived=1
    else
        echo "caught:   $f: ${new:0:70}"
    fi
    mv "$f.mutbak" "$f"
}
P=tests/core/test_formulas.py
mutate drake_mfc/core/_kernels.py "sd[m, k] = math.sqrt(variances[bm, m, k])" "sd[m, k] = variances[bm, m, k]" $P -k variances_are
mutate drake_mfc/core/rules.py "means + torch.sqrt(variances) * z" "means + variances * z" $P -k variances_are
mutate drake_mfc/core/tasks/moving_gaussian.py "math.sqrt(self.variance) * z" "self.variance * z" $P -k moving
mutate drake_mfc/core/tasks/task_allocation.py '        tasks = state["tasks"]
        record' '        tasks = self._arrivals(state["tasks"], state["tasks"][..., 3] > 0, t, seeds, space)
        record' $P -k before_arrivals
mutate drake_mfc/core/_kernels.py "pos[b, i, k] = lo[k] if x < lo[k] else (hi[k] if x > hi[k] else x)" "pos[b, i, k] = x" $P -k clips
mutate drake_mfc/core/avoidance.py "return space.clip(positions + av.h * vel)" "return positions + av.h * vel" $P -k clips
mutate drake_mfc/learn/ppo.py "            nv = self.value(self._flat(nxt))" "            nv = self.value(self._flat(nxt)) * (0.0 if done else 1.0)" $P -k bootstraps
mutate drake_mfc/learn/ppo.py "per = r.repeat_interleave(self.env.agents) if marl else r" "per = (r.repeat_interleave(self.env.agents) * torch.linspace(0.5, 1.5, r.numel() * self.env.agents)) if marl else r" $P -k common
mutate drake_mfc/core/tasks/formation.py "return means[comp] + math.sqrt(self.variance) * z" "return means[comp] + self.variance * z" $P -k formation_mixture
# plan realism (issue 20): each a behaviour a flight plan must keep
F=tests/flight/test_planning.py
R=tests/flight/test_plan_realism.py
mutate drake_mfc/flight/planning/plan.py "    if failed:
        err = PlanError(f\"the plan failed" "    if False:
        err = PlanError(f\"the plan failed" $F -k failing_plan
mutate drake_mfc/flight/planning/poly.py "s = np.clip((t - starts[idx]) / D[idx], 0.0, 1.0)" "s = np.clip((t - starts[idx]) / D[0], 0.0, 1.0)" $R -k unequal_length
mutate drake_mfc/flight/planning/poly.py "return c / D[:, None, None] ** np.arange(NCOEF)" "return c / D[0] ** np.arange(NCOEF)" $R -k unequal_length
mutate drake_mfc/flight/planning/plan.py "            full[:, 2, 0] = ar.altitude" "            full[:, 2, 0] = 1.0" $R -k altitude_scale
mutate drake_mfc/flight/config.py "xy = np.asarray(self.origin) + self.metres_per_unit * np.asarray(swarm_xy, dtype=np.float64)" "xy = np.asarray(swarm_xy, dtype=np.float64)" $R -k altitude_scale
mutate drake_mfc/flight/planning/plan.py "        p = poly.as_float32()
        return p, p.pack()" "        return poly, poly.as_float32().pack()" $R -k the_drone_flies
mutate drake_mfc/flight/planning/plan.py "    n = int(math.ceil(duration * rate))" "    n = int(math.ceil(duration * rate / 10))" $R -k check_rate_sees
mutate drake_mfc/flight/formats/planfile.py "        if _sha(image) != sha[n]:" "        if False:" $R -k altered_pieces
mutate drake_mfc/flight/formats/planfile.py "if csv is not None and PiecewisePoly.from_csv(csv.decode()).as_float32().pack() != poly.pack():" "if False:" $R -k altered_pieces
mutate drake_mfc/flight/config.py "np.linalg.norm(np.asarray(d) / self.radii, axis=-1)" "np.linalg.norm(np.asarray(d), axis=-1)" $R -k ellipsoid
mutate drake_mfc/flight/planning/compressed.py "    k = int(round(v))" "    k = int(v)" $R -k compressed_image
mutate drake_mfc/flight/planning/plan.py "        return self.planned - self.tracking - self.start" "        return self.planned - self.tracking" $R -k budget_that_does_not
mutate drake_mfc/flight/planning/closedloop.py "    if seam > SEAM_TOLERANCE and steps < G:" "    if False:" $R -k windowed
mutate drake_mfc/flight/planning/plan.py "                        frac <= a.closed_loop.max_motor," "                        True," $R -k 5m_jump
mutate drake_mfc/flight/formats/crazyswarm2.py "timescale=1.0, reverse=False, relative=False)" "timescale=1.0, reverse=False, relative=True)" $R -k export_crazyswarm2
mutate drake_mfc/flight/planning/plan.py "    T = sim_duration + R
" "    T = sim_duration + R / 2
" $R -k ramp_leaves
# the training score (issue 21): what progress.csv reports
S=tests/learn/test_training_score.py
mutate drake_mfc/learn/score.py "return (mean_return - self.zero) / gap" "return (mean_return - self.oracle) / (self.zero - self.oracle)" $S -k normalise
mutate drake_mfc/learn/score.py "return scenario.replace(agents=agents, control=" "return scenario.replace(control=" $S -k normalise
mutate drake_mfc/learn/run.py "scorer = Scorer(scenario, eval_episodes)" "scorer = Scorer(trainer.env.scenario, eval_episodes)" $S -k exact_reward
mutate drake_mfc/learn/run.py "trainer.steps // eval_every > before // eval_every" "trainer.steps // eval_every >= before // eval_every" $S -k schedule
mutate drake_mfc/learn/run.py 'clock0 = time.perf_counter() - (rows[-1]["elapsed_s"]' 'clock0 = time.perf_counter() - 0 * (rows[-1]["elapsed_s"]' $S -k resume
mutate drake_mfc/learn/score.py '"episodes": episodes, "model"' '"model"' $S -k cached
mutate drake_mfc/learn/run.py 'rows[-1].get("score", math.nan) >= stop_score' 'rows[-1].get("score", math.nan) > stop_score + 1e12' $S -k stop_at
# issue 22, section 5: behaviours no earlier test pinned
mutate drake_mfc/studies/limit.py "mu, w, var = _target(task, t)" "mu, w, var = _target(task, t + 1)" tests/studies/test_limit.py -k own_target
mutate drake_mfc/studies/limit.py "jc -= grid_w1(x, mu, w, var, lo, hi, max(4, grid // 2))" "jc -= grid_w1(x, mu, w, var, lo, hi, grid)" tests/studies/test_limit.py -k own_target
mutate drake_mfc/studies/limit.py "student_t.ppf(0.975, replicas - 1)" "student_t.ppf(0.95, replicas - 1)" tests/studies/test_limit.py -k 975
mutate drake_mfc/studies/sweep/spec.py '"episodes": self.episodes, ' '' tests/studies/test_sweep.py -k episode_count
mutate drake_mfc/studies/sweep/cells.py '    if "policy_safetensors_hex" in rec:' '    write_json(out / "cells" / f"{cid}.json", rec)
    if "policy_safetensors_hex" in rec:' tests/studies/test_sweep.py -k after_its_policy
mutate drake_mfc/env/controllers.py "return shape + nxt, nxt - now" "return shape + nxt, now - nxt" tests/env/test_rules_controller.py -k lead_the_target
mutate drake_mfc/env/evaluate.py "bad = ratios > av.stable_fraction" "bad = ratios > 2 * av.stable_fraction" tests/core/test_avoidance.py -k stability_threshold
Q=drake_mfc/flight/planning/quadrotor.py
mutate $Q "mx += -k_flap * rho * ly" "mx += k_flap * rho * ly" $R -k kernel_flies
mutate $Q "                cmd[k] = min(max(cmd[k], w_min), w_max)" "                pass" $R -k kernel_flies
mutate $Q "y[i] = s[i] + dt * (k2[i] - k1[i] * (1.0 / 3.0))" "y[i] = s[i] + dt * (k2[i] - k1[i] * 0.5)" $R -k kernel_flies
mutate drake_mfc/core/avoidance.py "scale = np.minimum(av.range, np.sqrt(dmin2_agent))" "scale = np.sqrt(dmin2_agent)" tests/core/test_avoidance.py -k stability_threshold
mutate drake_mfc/cli/plan.py '    check_output(out, (".mcap",), "--out")
    png' '    png' tests/cli/test_messages.py -k wrong_suffix
mutate drake_mfc/env/gym.py "        if unknown:
            raise TypeError(f\"drake_mfc env:" "        if False:
            raise TypeError(f\"drake_mfc env:" tests/env/test_adapters.py -k keyword_typo
mutate drake_mfc/learn/run.py 'return [] if found == ["config.yaml"] else found' 'return found' tests/learn/test_ppo.py -k interrupted
mutate drake_mfc/learn/policy.py "if k not in skip and json.dumps" "if json.dumps" tests/cli/test_messages.py -k changed_task_parameters
mutate drake_mfc/learn/run.py ', "task_params": scenario.to_dict()["task_params"]}' '}' tests/cli/test_messages.py -k changed_task_parameters
mutate drake_mfc/flight/planning/plan.py "[c.describe() for c in failed] + remedies(failed, arena, s.avoidance.c_rep))" "[c.describe() for c in failed])" tests/flight/test_planning.py -k failing_plan
# the lab flight's rules (issue 34): a take-off spread over the limit aborts; a supervisor fault in flight lands all
W=tests/flight/test_twin.py
mutate drake_mfc/flight/lab/phases.py "    if f.fl.takeoff_spread > a.flight.max_start_spread:" "    if f.fl.takeoff_spread < a.flight.max_start_spread:" $W -k take_off_packets
mutate drake_mfc/flight/lab/phases.py '((SV_TUMBLED, "tumbled"), (SV_CRASHED, "crashed"), (SV_LOCKED, "locked"))' '((SV_CRASHED, "crashed"), (SV_LOCKED, "locked"))' $W -k supervisor_fault
mutate drake_mfc/flight/lab/phases.py "        if bits >> bit & 1:
            why" "        if bits >> bit & 0:
            why" $W -k supervisor_fault
# messages (issue 34, section 5)
M=tests/cli/test_messages.py
mutate drake_mfc/cli/_common.py "            with tempfile.TemporaryFile(dir=out):
                pass" "            pass" $M -k cannot_be_made
mutate drake_mfc/flight/lab/phases.py "<= min(poly.duration, fl.aborted_at.get(n, math.inf)))" "<= poly.duration)" $M -k aborted_flight
mutate drake_mfc/env/resolve.py "    pol.check_fits(env)                 #" "    pass                 #" $M -k another_task
J=tests/cli/test_json.py
mutate drake_mfc/cli/_common.py "            sys.stdout = sys.stderr
" "
" $J -k evaluate_json
mutate drake_mfc/cli/_common.py '            self.doc["ok"] = False
' '
' $J -k evaluate_json
mutate drake_mfc/flight/planning/plan.py "if failed and set(failed) <= set(_SEPARATION):" "if failed:" $F -k c_rep_auto
mutate drake_mfc/flight/planning/plan.py "        if p is None:
            lo = mid" "        if p is not None:
            lo = mid" $F -k c_rep_auto
X=tests/test_extending.py
mutate drake_mfc/core/tasks/base.py "eps = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]" "eps = []" $X -k entry_point
mutate drake_mfc/env/resolve.py "if not (isinstance(cls, type) and issubclass(cls, Controller)):" "if False:" $X -k controller_of_the_users
mutate drake_mfc/learn/run.py "                run.write_all(final=done)" "                run.write_all()" tests/learn/test_ppo.py -k curve_is_redrawn
mutate drake_mfc/learn/run.py "if final or time.perf_counter() - self.drawn >= CURVE_EVERY_S:" "if True:" tests/learn/test_ppo.py -k curve_is_redrawn
T=tests/learn/test_training_score.py
mutate benchmarks/time_to_score.py 'order = sorted(runs, key=lambda r: (r["wall"] is None, ' 'order = sorted(runs, key=lambda r: (False, ' $T -k median_time
mutate benchmarks/time_to_score.py 'else max(r["ran_wall"], top) for r in mid)' 'else r["ran_wall"] for r in mid)' $T -k median_time
mutate benchmarks/time_to_score.py 'return value, any(r["wall"] is None for r in mid)' 'return value, mid[0]["wall"] is None' $T -k median_time
# the rehearsal (issue 34, 2): motors held, checks skipped only where they cannot hold, override undone
H=tests/flight/test_rehearsal.py
mutate drake_mfc/flight/lab/phases.py "            if link.set_param(MOTOR_OVERRIDE, 1, OVERRIDE_WRITE_S) != 1:" "            if link.set_param(MOTOR_OVERRIDE, 0, OVERRIDE_WRITE_S) != 0:" $H -k every_phase
mutate drake_mfc/flight/lab/phases.py "    if f.fl.rehearsal is not None:
        release_motors(f)" "    pass" $H -k every_phase
mutate drake_mfc/flight/lab/phases.py "    if f.rehearse:
        return None " "    if f.rehearse and False:
        return None " $H -k every_phase
mutate drake_mfc/flight/lab/phases.py '    link, arena = f.links[n], f.arena
    tel = link.telemetry["pose"]' '    if f.rehearse:
        return None
    link, arena = f.links[n], f.arena
    tel = link.telemetry["pose"]' $H -k ignores_tracking
mutate drake_mfc/flight/lab/phases.py "    if sequence + REHEARSAL_MARGIN_S <= PREFLIGHT_TIMEOUT_MAX_S:" "    if True:" $H -k window_fits
mutate drake_mfc/flight/twin/emulator.py "                if max(held) == 0:" "                if False:" $H -k holds_the_motors
# jerk-continuous joints (issue 34, 1)
mutate drake_mfc/flight/planning/poly.py "        for k in range(continuity + 1):" "        for k in range(3):" $F -k jerk_is_continuous
mutate drake_mfc/flight/planning/poly.py "            for k in range(1, continuity + 1):" "            for k in (1, 2):" $F -k jerk_is_continuous
mutate drake_mfc/flight/planning/plan.py "        if fallback is not None and all(c.ok for c in fallback.checks):" "        if False:" $F -k auto_continuity
# the cflib link reads no value it does not ask for (issue 33)
mutate drake_mfc/flight/lab/link.py "        lazy = not read_all_params and" "        lazy = False and" tests/flight/test_lab_flight.py -k crazyswarm2_order
# the firmware's controller (issue 34): its jerk feed-forward, derivative term, clamp, distribution and the check
W=tests/flight/test_firmware_controller.py
mutate drake_mfc/flight/planning/firmware.py "return np.stack([-np.sum(h * yb, axis=-1), np.sum(h * xb, axis=-1)], axis=-1)" "return np.stack([np.sum(h * yb, axis=-1), np.sum(h * xb, axis=-1)], axis=-1)" $W -k feed_forward
mutate drake_mfc/flight/planning/firmware.py "+ kd_omega_rp * ed_roll" "+ 0.0 * ed_roll" $W -k kicks
mutate drake_mfc/flight/planning/firmware.py "    ed_pitch = (-(sp_pitch - c[9]) - (g_pitch - c[7])) / dt_c" "    ed_pitch = (-(g_pitch - c[7])) / dt_c" $W -k kicks
mutate drake_mfc/flight/planning/firmware.py "return (thrust_cmd, int(_clamp(Mx, -32000.0, 32000.0))," "return (thrust_cmd, int(Mx)," $W -k kicks
mutate drake_mfc/flight/planning/firmware.py "    r = int(roll_cmd / 2.0)" "    r = int(roll_cmd)" $W -k kicks
mutate drake_mfc/flight/planning/plan.py "    return Check(\"firmware_motors\", frac, lim, w[\"name\"], w[\"peak_motor_t\"] - t0, frac <= lim," "    return Check(\"firmware_motors\", frac, lim, w[\"name\"], w[\"peak_motor_t\"] - t0, True," $W -k refuses_acceleration
# a fleet laid out for the swarm (issue 33, 1)
L=tests/flight/test_fleet_layout.py
mutate drake_mfc/flight/planning/layout.py "        if len(members) > per_radio:" "        if len(members) > per_radio + 1:" $L -k every_problem
mutate drake_mfc/flight/planning/layout.py "        if len(dongles) > 1:" "        if len(dongles) > 2:" $L -k every_problem
mutate drake_mfc/flight/planning/layout.py "        if a in seen:" "        if False:" $L -k every_problem
mutate drake_mfc/flight/planning/layout.py "    need = (arena.separation.horizontal + 2 * arena.closed_loop.max_tracking_error" "    need = (arena.separation.horizontal + arena.closed_loop.max_tracking_error" $L -k budget_spacing
mutate drake_mfc/flight/planning/layout.py "    return arena.merged({\"metres_per_unit\": arena.metres_per_unit * f, \"seconds_per_unit\": arena.seconds_per_unit * f," "    return arena.merged({\"metres_per_unit\": arena.metres_per_unit * f, \"seconds_per_unit\": arena.seconds_per_unit," $L -k hundred_drones
mutate drake_mfc/flight/planning/layout.py "    reach = np.abs(spots[:, :2] - o).max(axis=0) + EDGE_MARGIN" "    reach = np.abs(spots[:, :2] - o).max(axis=0)" $L -k hundred_drones
# plans for a hundred (issue 33, 2)
S=tests/flight/test_plan_scale.py
mutate drake_mfc/flight/planning/pairs.py "                dz = (P[g, j, 2] - zi) * inv_radii[2]" "                dz = (P[g, j, 2] - zi) * inv_radii[0]" $S -k brute_force
mutate drake_mfc/flight/planning/plan.py "                    if failed and set(failed) <= FIT_SENSITIVE else None)" "                    if failed else None)" $S -k fitted_twice
mutate drake_mfc/flight/planning/plan.py "            full[:, :2] = cs[:, 2 * i:2 * i + 2]" "            full[:, :2] = cs[:, i:i + 2]" $R -k budget_agree
mutate drake_mfc/common/ros_msgs.py "    pad = -(len(head) - 4) % 8" "    pad = -len(head) % 8" $S -k fast_pose_encoder
# several radios (issue 33, 3)
Q=tests/flight/test_radios.py
mutate drake_mfc/flight/lab/radio.py "            for b, pl in zip(broadcasts, payloads):
                b.send_copy(pl)
" "            for b, pl in zip(broadcasts, payloads):
                b.send_copy(pl)
                clock.sleep(delay_ms / 1000.0)
" $Q -k together
mutate drake_mfc/flight/lab/phases.py "    a = f.arena
    groups = broadcast_groups(f.fleet, f.names, udp=f.backend.udp_broadcasts)" "    a = f.arena
    groups = None" $Q -k one_broadcast_a_radio
mutate drake_mfc/flight/lab/phases.py "        if age > 0.5 * f.arena.flight.link_timeout:" "        if age > 5 * f.arena.flight.link_timeout:" $Q -k silent_radio
mutate drake_mfc/flight/lab/radio.py "        if key[0] != \"radio\" and not (udp and key[0] == \"udp\"):
            return None" "        if key[0] != \"radio\" and not (udp and key[0] == \"udp\"):
            continue" $Q -k three_radios_of_ten
mutate drake_mfc/flight/lab/radio.py "        out[n] = max(TELEMETRY_MIN_HZ, min(float(log_rate), share))" "        out[n] = float(log_rate)" $Q -k telemetry_fits
mutate drake_mfc/flight/lab/upload.py "link.start_log(\"pose\", res._log, self.log_rates[n], op)" "link.start_log(\"pose\", res._log, 10.0, op)" $Q -k radios_rate
mutate drake_mfc/flight/lab/radio.py "            mag = int(((1 << 9) - 1) * (abs(q[i]) / _SQRT1_2) + 0.5)" "            mag = int(((1 << 9) - 1) * abs(q[i]) + 0.5)" $Q -k quatcompress
mutate drake_mfc/flight/lab/radio.py "            negbit = int((q[i] < 0) ^ negate)" "            negbit = int(q[i] < 0)" $Q -k quatcompress
mutate drake_mfc/flight/twin/emulator.py "            self._packed_items(\"extpose_packed\", d, 1, _POSE_PACKED_ITEM)" "            self._packed_items(\"extpose_packed\", d, 0, _POSE_PACKED_ITEM)" $Q -k own_item
mutate drake_mfc/flight/lab/setup.py "            packed |= set(ids)" "            pass" $Q -k forwarder_packs
mutate drake_mfc/flight/lab/phases.py "            up += s[\"stateEstimate.z\"] > UP_HEIGHT" "            up += 1" $Q -k status_lines
mutate drake_mfc/flight/lab/phases.py "        if f.clock.monotonic() >= t_status:" "        if False:" $Q -k one_broadcast_a_radio
mutate drake_mfc/flight/twin/emulator.py "            if addr == self.broadcast_from:                 # no acknowledgement for the broadcast address
                continue" "            if False:
                continue" $Q -k emulated_radio_broadcasts
mutate drake_mfc/flight/twin/emulator.py "                        host, [d for d in self.drones.values() if d.host == host], radio))" "                        host, list(self.drones.values()), radio))" $Q -k emulated_radio_broadcasts
mutate drake_mfc/flight/lab/radio.py "        if key[0] != \"radio\" and not (udp and key[0] == \"udp\"):" "        if key[0] != \"radio\":" $Q -k two_emulated_radios
mutate drake_mfc/flight/lab/upload.py "    pilot, rest = up.names[:1], up.names[1:]" "    pilot, rest = [], up.names" tests/flight/test_lab_flight.py -k empty_cache
mutate drake_mfc/flight/lab/link.py "            stats.start = lambda: None" "            pass" tests/flight/test_lab_flight.py -k latency_pings
mutate drake_mfc/flight/lab/radio.py "    if not concurrent or len(links) < 2:" "    if True:" $Q -k close_all
mutate drake_mfc/flight/lab/link.py "            incoming.stop()
            incoming.join(INCOMING_STOP_S)" "            pass" tests/flight/test_lab_flight.py -k middle_of_an_upload
mutate drake_mfc/flight/lab/link.py "        self.cf = lab_crazyflie()(rw_cache=str(cache_dir))" "        from cflib.crazyflie import Crazyflie; self.cf = Crazyflie(rw_cache=str(cache_dir))" tests/flight/test_lab_flight.py -k packet_loss
mutate drake_mfc/flight/lab/link.py "                        if not p.cancelled:" "                        if True:" tests/flight/test_lab_flight.py -k resends_run
mutate drake_mfc/flight/lab/link.py "            stuck = self._busy_since is not None and now - self._busy_since > self.STUCK_S" "            stuck = False" tests/flight/test_lab_flight.py -k resends_run
mutate drake_mfc/cli/emulate.py "    signal.signal(signal.SIGINT, signal.default_int_handler)" "    pass" $Q -k ctrl_c_ignored
mutate drake_mfc/flight/twin/emulator.py "                self._packet_time.t = air - self._t0" "                pass" $Q -k broadcasts_to_its_drones
mutate drake_mfc/flight/planning/poly.py "        k = min(max(bisect.bisect_right(starts, t) - 1, 0), len(starts) - 1)" "        k = min(max(bisect.bisect_left(starts, t) - 1, 0), len(starts) - 1)" tests/flight/test_planning.py -k one_sample
mutate drake_mfc/flight/planning/poly.py "        t = min(max(float(t), 0.0), duration)" "        t = float(t)" tests/flight/test_planning.py -k one_sample
mutate drake_mfc/flight/twin/emulator.py "                if not d._stop.is_set():
                    d.sim_step()" "                if not d._stop.is_set():
                    pass" $Q -k two_emulated_radios
mutate drake_mfc/flight/twin/emulator.py "            self._stamped = True" "            self._stamped = False" $Q -k arrival_not
mutate drake_mfc/flight/lab/radio.py "                rounds.append((first, last))" "                rounds.append((first, first))" $Q -k together
# packed positions for bodies tracked without an orientation (stop 41)
mutate drake_mfc/flight/lab/radio.py "LOC_POSITION_PACKED = 2" "LOC_POSITION_PACKED = 1" $Q -k four_a_packet
mutate drake_mfc/flight/lab/radio.py "POSITIONS_PER_PACKET = 4" "POSITIONS_PER_PACKET = 2" $Q -k four_a_packet
mutate drake_mfc/flight/lab/setup.py "    return q is not None and len(q) == 4 and all(math.isfinite(float(v)) for v in q)" "    return q is not None and len(q) == 4" $Q -k forwarder_packs
mutate drake_mfc/flight/lab/setup.py "                        link.send_extpos(p)" "                        link.send_extpose(p, q)" tests/flight/test_lab_flight.py -k motion_capture_positions
mutate drake_mfc/flight/twin/emulator.py "            if self.radio_id is not None and i == self.radio_id:
                self._external_position(kind" "            if self.radio_id is not None:
                self._external_position(kind" $Q -k packed_positions
mutate drake_mfc/flight/twin/emulator.py "            self._packed_items(\"extpos_packed\", d, 0, _POSITION_PACKED_ITEM)" "            self._packed_items(\"extpos_packed\", d, 1, _POSITION_PACKED_ITEM)" $Q -k packed_positions
mutate drake_mfc/flight/twin/emulator.py "        for k in range(start, len(d) - item.size + 1, item.size):" "        for k in range(start, len(d) - item.size, item.size):" $Q -k packed_positions
mutate drake_mfc/flight/lab/radio.py "        return u.port & 0xFF if u.port is not None else None" "        return None" tests/flight/test_lab_flight.py -k packed_on_each
mutate drake_mfc/flight/lab/upload.py "    mocap.use_broadcasts({key: (backend.broadcaster(broadcast_uri(fleet, ns), 1, 0.0)," "    mocap.use_broadcasts({key: (backend.broadcaster(fleet.robot(ns[0]).uri, 1, 0.0)," tests/flight/test_lab_flight.py -k packed_on_each
mutate drake_mfc/flight/lab/upload.py "                          for key, ns in groups.items() if key not in shared})" "                          for key, ns in groups.items()})" $Q -k share_a_packed
mutate drake_mfc/flight/planning/layout.py "        if key[0] != \"radio\":
            continue" "        if key[0] == \"radio\":
            continue" tests/flight/test_fleet_layout.py -k end_alike
mutate drake_mfc/flight/planning/layout.py "    tracked = [n for n in names if fleet.uses_mocap(n)]" "    tracked = list(names)" tests/flight/test_fleet_layout.py -k end_alike
# the emulated lab's motion capture (stop 41)
L=tests/flight/test_lab_flight.py
mutate drake_mfc/flight/twin/emulator.py "            self.estimate = self.estimate + (self.true_pos - body_before)" "            pass" $L -k seen_where_it_flies
mutate drake_mfc/flight/twin/emulator.py "        return {n: ([float(v) for v in d.true_pos], [0.0, 0.0, 0.0, 1.0]) for n, d in self.drones.items()}" "        return {n: ([float(v) for v in d.estimate], [0.0, 0.0, 0.0, 1.0]) for n, d in self.drones.items()}" $L -k bodies_not_the_estimates
mutate drake_mfc/flight/twin/emulator.py "                self.true_pos = np.array([body[0], body[1], max(0.0, body[2])])     # not through the floor" "                self.true_pos = body" $L -k seen_where_it_flies
mutate drake_mfc/flight/twin/processes.py "            if any(self.fleet.uses_mocap(n) for n in self.fleet.names):" "            if False:" $L -k seen_where_it_flies
mutate drake_mfc/cli/_flight.py "    if system is None and emu is not None:" "    if False:" $L -k seen_where_it_flies
mutate drake_mfc/flight/lab/setup.py "                self._lines.append({\"error\": f\"the motion-capture source failed ({type(e).__name__}: {e})\"})" "                pass" $L -k bodies_not_the_estimates
# the start's last copy closed over the radios (stop 41)
mutate drake_mfc/flight/lab/radio.py "            if k >= planned and (len(broadcasts) < 2 or last - first <= TIGHT_ROUND_S" "            if k >= planned and (len(broadcasts) < 2 or True" $Q -k together
mutate drake_mfc/flight/lab/radio.py "                                 or k >= planned + TIGHTEN_EXTRA):" "                                 or k >= planned + 2 * TIGHTEN_EXTRA):" $Q -k together
mutate drake_mfc/flight/lab/radio.py "            if k >= planned and (len(broadcasts) < 2 or" "            if k >= planned and (False or" $Q -k together
mutate drake_mfc/flight/lab/radio.py "        extra = TIGHTEN_EXTRA if len(groups) > 1 else 0" "        extra = 0" tests/flight/test_plan_realism.py -k allowance
# truth (issue 43): the controller that flies is the one checked; what the firmware has; reports that are true
T=tests/flight/test_truth.py
mutate drake_mfc/flight/lab/setup.py "        if int(v) != ctrl:" "        if False:" $T -k picks_another
mutate drake_mfc/flight/lab/setup.py "    if got != ctrl:" "    if False:" $T -k running_another
mutate drake_mfc/flight/lab/setup.py "            if not math.isclose(v, g, rel_tol=1e-5, abs_tol=1e-9):" "            if False:" $T -k gains_other
mutate drake_mfc/flight/lab/setup.py "        writes.append((CONTROLLER_PARAM, float(ctrl)))" "        pass" $T -k silent_on_the_controller
mutate drake_mfc/flight/twin/emulator.py "        elif wanted == 0:
            running = 1" "        elif wanted == 0:
            running = 2" $T -k selects_controllers
mutate drake_mfc/flight/lab/setup.py "    if not rt.battery_monitored:" "    if True:" $T -k power_management
mutate drake_mfc/flight/lab/phases.py "    if lost:
        return \"unknown\"" "    if False:
        return \"unknown\"" $T -k "kill_9"
mutate drake_mfc/flight/lab/phases.py "    if z > GROUND_Z:" "    if z < GROUND_Z:" $T -k "stage_is"
mutate drake_mfc/flight/lab/phases.py "    for bit, what in ((SV_CRASHED, \"crashed\"), (SV_TUMBLED, \"tumbled\"), (SV_LOCKED, \"locked (emergency stop)\")):" "    for bit, what in ((SV_CRASHED, \"crashed\"),):" tests/flight/test_twin.py -k supervisor_fault
mutate drake_mfc/flight/lab/radio.py "        return arrival if drone is None or self.offset is None else drone + self.offset" "        return arrival" $T -k host_stall
mutate drake_mfc/flight/lab/phases.py "    f.resumed = now" "    pass" $T -k host_stall
mutate drake_mfc/flight/lab/radio.py "            self._wrap_ms += STAMP_WRAP_MS" "            pass" $T -k stamps
mutate drake_mfc/flight/planning/plan.py "            if v >= need:
                break" "            if True:
                break" $T -k "defaults and 50"
# closed loop (issue 42): the firmware's go_to, the checked commands, the fleet as the plant
C=tests/flight/test_closed_loop.py
mutate drake_mfc/flight/planner.py "    c[..., 2] = ddx0 / 2" "    c[..., 2] = ddx0" $C -k blends
mutate drake_mfc/flight/planner.py "        goal = goal + p0" "        goal = goal" $C -k relative
mutate drake_mfc/flight/twin/emulator.py "            goal = (self.estimate.copy(), self.true_vel.copy(), np.zeros(3))" "            goal = (self.true_pos * 0, self.true_vel.copy(), np.zeros(3))" $C -k stopped_planner
mutate drake_mfc/flight/twin/emulator.py "            self._push = self._push * math.exp(-dt / PUSH_RECOVERY_S)" "            self._push = self._push" $C -k gust_pushes
mutate drake_mfc/flight/lab/closedloop.py "            bad = (d < req) & (ok[iu] | ok[ju])" "            bad = (d < 0) & (ok[iu] | ok[ju])" $C -k "break_the_separation"
mutate drake_mfc/flight/lab/closedloop.py "            if ok[i]:
                self.f.links[n].go_to" "            if True:
                self.f.links[n].go_to" $C -k only_flies
mutate drake_mfc/flight/lab/closedloop.py "        discrete_state.get_mutable_vector(int(self._x)).SetFromVector(x.reshape(-1))" "        pass" $C -k displaced
mutate drake_mfc/flight/lab/closedloop.py "        return phase == \"closed loop\" and self.loop is not None" "        return False and self.loop is not None" $C -k "judged_against"
mutate drake_mfc/core/tasks/base.py "        state = res.state" "        pass" $C -k measured_positions
mutate drake_mfc/flight/lab/closedloop.py "        near = np.einsum(\"pd,pd->p\", gap, gap) < req * req" "        near = np.einsum(\"pd,pd->p\", gap, gap) < 0.25 * req * req" $C -k prefilter
# each firmware's own commands and clock (issue 47)
V=tests/flight/test_firmware_versions.py
mutate drake_mfc/flight/lab/radio.py "    if protocol < HL_SINCE[HL_START_TRAJECTORY_2]:" "    if False:" $V -k "protocol_7_fleet_starts or packers"
mutate drake_mfc/flight/lab/radio.py "    if protocol < HL_SINCE[HL_GO_TO_2]:" "    if False:" $V -k "closed_loop_with_go_to or packers"
mutate drake_mfc/flight/lab/radio.py "    return min(known) if known else PROTOCOL_LATEST" "    return max(known) if known else PROTOCOL_LATEST" $V -k mixed_radio
mutate drake_mfc/flight/lab/phases.py "            payloads.append(payload(radio_protocol(f, names)) if callable(payload) else payload)" "            payloads.append(payload(12) if callable(payload) else payload)" $V -k "mixed_radio or protocol_7_fleet_starts"
mutate drake_mfc/flight/twin/emulator.py "        if handler is None or COMMAND_SINCE.get(cmd, 0) > self.protocol_version:" "        if handler is None:" $V -k refuses_a_command
mutate drake_mfc/flight/lab/radio.py "                    self.skew = sum((x[1] - dm) * (x[2] - om) for x in b) / sxx" "                    self.skew = 0.0" $V -k "clock"
mutate drake_mfc/flight/lab/radio.py "        return arrival if drone is None or self.offset is None else drone + self.offset + self.skew * drone" "        return arrival if drone is None or self.offset is None else drone + self.offset" $V -k fits_the_drones_clock
mutate drake_mfc/flight/lab/phases.py "        if tel is None or n in f.fl.clock_rates or abs(tel.rate - 1.0) <= CLOCK_RATE_NOTE:" "        if tel is None or abs(tel.rate - 1.0) <= CLOCK_RATE_NOTE:" $V -k "named_once"
# the firmware in the loop (issue 47)
X=tests/flight/test_sitl.py
mutate drake_mfc/flight/twin/sitl.py "                elif data[0] >> 4 == PORT_SIM and data[0] & 0x03 == 0 and len(data) == 9:" "                elif data[0] == _header(PORT_SIM, 0) and len(data) == 9:" $X -k socket_protocol
mutate drake_mfc/flight/twin/sitl.py "ROTOR_XY = np.array([[ARM, -ARM], [-ARM, -ARM], [-ARM, ARM], [ARM, ARM]])" "ROTOR_XY = np.array([[ARM, ARM], [-ARM, ARM], [-ARM, -ARM], [ARM, -ARM]])" $X -k turn_the_body
mutate drake_mfc/flight/twin/sitl.py "THRUST_PER_PWM = 1.0 / (4 * 132000.0)" "THRUST_PER_PWM = 1.0 / 132000.0" $X -k hovers
mutate drake_mfc/flight/twin/sitl.py "    a = [int(max(-32768.0, min(32767.0, v / G_PER_LSB))) for v in acc_g]" "    a = [int(max(-32768.0, min(32767.0, v / G_PER_LSB / 9.81))) for v in acc_g]" $X -k sensor_packets
# the closed loop re-aims a gusted drone, lands everyone for one that does not follow (issue 46, section 3)
mutate drake_mfc/flight/lab/closedloop.py "        if now - t0 >= FOLLOW_S and off > FOLLOW_SHRINK * peak:" "        if now - t0 >= FOLLOW_S and off > 2 * peak:" tests/flight/test_closed_loop.py -k "does_not_follow or follow_rule"
mutate drake_mfc/flight/lab/closedloop.py "        if not self._looping(phase):
            return super().tracking_fault(n, phase, off, est, want)" "        if True:
            return super().tracking_fault(n, phase, off, est, want)" tests/flight/test_closed_loop.py -k gusted
mutate drake_mfc/flight/lab/closedloop.py "        peak = max(peak, off)" "        peak = off" tests/flight/test_closed_loop.py -k follow_rule
mutate drake_mfc/flight/lab/closedloop.py "            if d < PAIR_FRACTION * self.arena.separation.horizontal:      # a pair's latched estimates: too close" "            if False:" tests/flight/test_closed_loop.py -k pair_closer
# the closed loop at a lab's N (issue 46): the observer, the sizes, the calibration, a drone that leaves,
# the feed-forward command path, the emulator's lag and drift
O=tests/env/test_observer.py
mutate drake_mfc/env/observer.py "    return agents / (agents + prior_agents)" "    return prior_agents / (agents + prior_agents)" $O -k gain_weighs
mutate drake_mfc/env/observer.py "            self.particles[b, j] = x[b, who].to(self.particles.dtype)" "            pass" $O -k "mixture or equal_share"
mutate drake_mfc/env/observer.py "        seeds = torch.full((env.batch_size,), -(s.seed + 1), dtype=torch.int64)" "        seeds = torch.full((env.batch_size,), s.seed + 1, dtype=torch.int64)" $O -k open_loop_exactly
mutate drake_mfc/env/observer.py "        self.particles = dynamics.targets(self.particles, u, self._seeds, env.t, self.space,
                                          env.scenario.noise.std)" "        self.particles = dynamics.targets(self.particles, u, self._seeds, env.t, self.space)" $O -k open_loop_exactly
mutate drake_mfc/env/observer.py "            idx = torch.nonzero(flying[b]).flatten() if flying is not None else torch.arange(env.agents)" "            idx = torch.arange(env.agents)" $O -k has_left
mutate drake_mfc/env/swarm.py "        h = self.histogram() if self.observed_histogram is None else self.observed_histogram" "        h = self.histogram()" $O -k mixture
mutate drake_mfc/env/observer.py "    return float(header.get(\"prior_agents\", 0.0) or 0.0)" "    return 0.0" $O -k header_sets
mutate drake_mfc/flight/lab/closedloop.py "            vel = now_v + step * np.minimum(1.0, room / np.maximum(norm, 1e-12))" "            pass" $C -k "linear_setpoint_follows"
L=tests/learn/test_calibrate.py
mutate drake_mfc/learn/calibrate.py "    ok = (gain >= 0).all(axis=1)" "    ok = (gain >= 0).any(axis=1)" $L -k choice
mutate drake_mfc/learn/ppo.py "        return (episodes_started // self.config.num_envs) % len(self.sizes)" "        return 0" $L -k in_turn
C=tests/flight/test_closed_loop.py
mutate drake_mfc/flight/lab/phases.py "    if vbat is None or crit is None or f.rehearse or phase == \"landing\" or not vbat < crit:" "    if vbat is None or crit is None or f.rehearse or phase == \"landing\" or vbat < crit:" $C -k "below_voltage_critical or above_voltage_critical"
mutate drake_mfc/flight/lab/phases.py "    if now - since < BATTERY_CRITICAL_S:" "    if False:" $C -k open_loop_lands_everyone_for_a_battery
mutate drake_mfc/flight/lab/closedloop.py "        if stay < need:" "        if False:" $C -k fleet_minimum
mutate drake_mfc/flight/lab/closedloop.py "        ok_smooth, d_smooth = self.commander.propose(now, smooth, which=self.flying & ~linear)" "        ok_smooth, d_smooth = self.commander.propose(now, smooth, which=~linear)" $C -k lands_alone
mutate drake_mfc/flight/lab/closedloop.py "        fly = context.get_discrete_state(self._fly).value() > 0.5
        if fly.all():" "        fly = context.get_discrete_state(self._fly).value() > 0.5
        if True:" $C -k "lands_alone or fleet_plant_counts"
mutate drake_mfc/flight/lab/phases.py "    if n in f.left:
        return None" "    if False:
        return None" $C -k lands_alone
mutate drake_mfc/flight/lab/closedloop.py "            straight, _ = go_to_piece(p, v, acc, targets, duration, linear=True)" "            straight, _ = go_to_piece(p, v, acc, targets, duration)" $C -k linear_piece
mutate drake_mfc/flight/lab/radio.py "int(bool(linear)), x, y, z, 0.0," "0, x, y, z, 0.0," $C -k "linear_piece or falls_back"
mutate drake_mfc/flight/lab/closedloop.py "        for i in np.flatnonzero(which & (out | (speed > a.v_max) | (accel > a.a_max) | (jump > max_jump))):" "        for i in np.flatnonzero(which & (out | (speed > a.v_max) | (accel > a.a_max))):" $C -k falls_back
mutate drake_mfc/flight/twin/emulator.py "        self._weak_pos = self._weak_pos + (self.faults.weak * np.asarray(vel)" "        self._weak_pos = self._weak_pos + (np.asarray(vel)" $C -k weak_motor
mutate drake_mfc/flight/twin/emulator.py "                meas = np.asarray(meas) + self._estimate_bias" "                meas = np.asarray(meas)" $C -k drifting_estimate
exit $survived
