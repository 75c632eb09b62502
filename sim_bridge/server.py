"""The real-time simulation server (``towline sim``): the truth of a SITL run.

One process steps the world (``sim_bridge.world``: the payload rigid body (A-30) with ground contact, every
vehicle, point mass or JSBSim multirotor, and the elastic cables between them, with the chapter 6 winch leader's
body and its three winch cables as vehicle 0, docs/winch-leader-sitl.md) at ``dt``, each vehicle behind its
embedded PX4-compatible autopilot (``sim_bridge.autopilot``; the winch leader behind
``sim_bridge.winch_autopilot``) or, with ``--autopilot px4``, as the HIL simulator of a real PX4
(``sim_bridge.px4_hil``); the payload's IMU node broadcasts the signed payload stream, the monitoring bus the
run's health.  The loop is paced to the wall clock (``sim_bridge.pacing``): if it falls behind it runs slower
than real time rather than taking bigger steps or catching up in a burst, and says so (real-time factor, step
lag, ``slips`` and ``slipped_s``).  Every MAVLink datagram it sends or receives goes into the run's
``telemetry.tlog``; the truth is logged to ``truth.npz``; statistics to ``sim_stats.json``.  SIGINT/SIGTERM stop
it cleanly with everything flushed.

Nothing lost (issue 7): the truth is also flushed as it goes, in chunks a killed server leaves behind
(``sim_bridge.truth_log``: ``TruthLog``, and ``load_truth`` that reads either).
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import threading

import numpy as np

from sim_bridge.monitor_bus import MonitorPublisher
from sim_bridge.pacing import Pacer, ServerStats
from sim_bridge.physics import rigid_body, towing
from sim_bridge.ports import check_port_plan
from sim_bridge.px4_hil import PX4_AIRFRAME, Px4HilFleet, hil_sensor_every
from sim_bridge.server_options import (
    AGENT_LINK_RATES_HZ,
    WINCH_LEADER_LINK_RATES_HZ,
    ServerOptions,
    check_simulable,
    embedded_autopilot_params,
)
from sim_bridge.tlog import TlogWriter
from sim_bridge.truth_log import TRUTH_KEYS, WINCH_TRUTH_KEYS, TruthLog
from sim_bridge.vehicles import IDLE, VehicleCommand
from sim_bridge.world import World
from towline.attitude import quat_to_mrp
from towline.faults import FaultInjector, stream_seed
from towline.jsonfile import OutputWriteError, write_json_atomic
from towline.mission_window import read_mission_window
from towline.scenario import Scenario, ScenarioError

log = logging.getLogger(__name__)


class SimServer:
    """Build from a scenario; ``run()`` until the duration or a stop signal."""

    def __init__(self, sc: Scenario, opts: ServerOptions):
        check_simulable(sc)
        self.sc, self.opts = sc, opts
        self.dt = sc.rates.physics_dt_s
        self.px4 = opts.autopilot == "px4"
        if opts.autopilot not in ("embedded", "px4"):
            raise ValueError(f"ServerOptions.autopilot must be 'embedded' or 'px4', got {opts.autopilot!r}")
        if self.px4:
            self._hil_every = hil_sensor_every(sc, opts.vehicle, opts.hil_sensor_rate_hz)
        self.winch = sc.payload.present and sc.agents.leader_kind == "winch"
        if self.winch and (self.px4 or opts.winch_start is None):
            problem = "the winch leader needs the embedded autopilot and its start (ServerOptions.winch_start)"
            raise ScenarioError(sc.source, "agents.leader_kind", problem)
        if not self.px4:  # before any socket: the whole plan, not the first bind that fails
            check_port_plan(sc, sc.vehicles.count if sc.free_flight else sc.agents.n_agents, self._ports())
        self.stats = ServerStats()
        self._stop = threading.Event()
        # issue 15, class 12: a launcher's airborne start (it writes the mission file) holds until its mission.
        # Point vehicles only: a JSBSim multirotor's rotors and inner loops must fly to settle into their hover;
        # held from its first step it was released mid-transient (measured: two cables slack for 20 ms at the
        # release). Its run reports where the mission started instead (sitl.started_as_planned)
        self._pin_start = (not self.px4 and opts.vehicle == "point" and sc.payload.present
                           and sc.scenario.start == "airborne" and opts.mission_file is not None)  # fmt: skip
        self._pinned = False
        self._outage_windows: list[tuple[float, float]] | None = None
        self._in_outage = False
        out = opts.out_dir
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(out / "telemetry.tlog") if out is not None else None
        tap = self.tlog.write if self.tlog is not None else None
        self.world = World(sc, opts, PX4_AIRFRAME if self.px4 else {})
        self.hil = None  # PX4 mode: the PX4 instances (sim_bridge.px4_hil.Px4HilFleet)
        if opts.payload_pod and not (self.px4 and self.world.spec is not None):
            raise ScenarioError(sc.source, "payload.present", "a payload sensor pod (--payload-pod) needs a payload "
                                "and --autopilot px4: the pod is one more PX4 instance")  # fmt: skip
        if self.px4:
            s = sc.scenario
            homes = [v.state().position_m for v in self.world.vehicles]
            if opts.payload_pod:  # the pod: instance len(vehicles), at the payload's CoG (its identity mounting)
                homes.append(self.world.payload_x[4:7].copy())
            self.hil = Px4HilFleet(
                homes, (s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_m), self._hil_every,
                port_base=opts.hil_port_base, noise=opts.hil_noise, seed=s.seed, gravity_m_s2=sc.payload.gravity_m_s2,
                mag_year=opts.mag_year, timeout_s=opts.lockstep_timeout_s, tap=tap, host=opts.hil_host,
            )  # fmt: skip
            self.commands = [IDLE] * len(self.world.vehicles)
        else:
            self._build_autopilots(tap)
        self.monitor = MonitorPublisher(opts.monitor_dest, tap=tap)
        self.imu = None
        if sc.payload.present and not opts.payload_pod:  # with a pod, towline payload-node is the producer
            from sim_bridge.payload_imu import ImuNoise, PayloadImuNode

            noise = ImuNoise() if opts.sensor_noise else ImuNoise.none()
            self.imu = PayloadImuNode(opts.key, dest=opts.payload_stream_dest, noise=noise, seed=sc.scenario.seed,
                                      tap=tap)  # fmt: skip
        self.truth = TruthLog(opts.out_dir, TRUTH_KEYS + (WINCH_TRUTH_KEYS if self.winch else ()))
        self._incomplete: dict[str, str] = {}  # output file -> why the device refused it (issue 15, class 9)

    # --- construction -------------------------------------------------------------------

    def _ports(self) -> dict:
        o = self.opts
        return {"payload_stream": o.payload_stream_dest[1], "monitor": o.monitor_dest[1], "gcs": o.gcs_port,
                "offboard_local_base": o.offboard_local_base, "offboard_remote_base": o.offboard_remote_base,
                "offboard_remote_high_base": o.offboard_remote_high_base,
                "gcs_local_base": o.gcs_local_base}  # fmt: skip

    def ready_info(self) -> dict:
        """What the ready file says: with the embedded autopilots, each vehicle's LOCAL_NED origin in the shared
        frame (its spawn point, exactly; towline run passes it to the agents: GPS_GLOBAL_ORIGIN's degE7 would round
        it to ~1 cm, agents.agent.local_origin).  PX4 sets its own origin at its first GPS fix: not given."""
        info: dict = {"ready": True}
        if not self.px4:
            info["local_origins_ned_m"] = [[float(v) for v in ap.start_ned_m] for ap in self.autopilots]
        return info

    def _build_autopilots(self, tap) -> None:
        from sim_bridge.autopilot import EmbeddedAutopilot
        from sim_bridge.command_pipeline import CommandPipeline

        o, sc = self.opts, self.sc
        airborne = sc.scenario.start == "airborne"
        self.autopilots = []
        vf = o.vehicle_fault if o.vehicle_fault is not None and o.vehicle_fault.active else None
        for i, veh in enumerate(self.world.vehicles):
            st = veh.state()
            fault = FaultInjector(vf, stream_seed(vf, sc.scenario.seed, i)) if vf is not None else None
            fault_out = FaultInjector(vf, stream_seed(vf, sc.scenario.seed, 1000 + i)) if vf is not None else None
            common = dict(
                origin_lat_deg=sc.scenario.origin_lat_deg,
                origin_lon_deg=sc.scenario.origin_lon_deg, origin_alt_m=sc.scenario.origin_alt_m,
                start_ned_m=st.position_m, tap=tap, offboard_local_base=o.offboard_local_base,
                offboard_remote_base=o.offboard_remote_base, offboard_remote_base_high=o.offboard_remote_high_base,
                gcs_local_base=o.gcs_local_base, gcs_remote_port=o.gcs_port,
                control_rate_hz=o.autopilot_rate_hz, start_armed=airborne,
                offboard_fault=fault, offboard_fault_out=fault_out,
            )  # fmt: skip
            if self.winch and i == 0:
                from sim_bridge.winch_autopilot import HoldGains, WinchLeaderAutopilot

                w = sc.winch_leader
                common["control_rate_hz"] = 1.0 / self.dt
                ap = WinchLeaderAutopilot(
                    i, mass_kg=veh.mass_kg, max_thrust_N=veh.max_force_N, offboard_rates_hz=WINCH_LEADER_LINK_RATES_HZ,
                    hold_gains=HoldGains(K=w.K, beta=w.beta, k=w.k, zeta=w.zeta, k_p=w.k_p, k_d=w.k_d), **common,
                )  # fmt: skip
                ws = self.opts.winch_start
                _, length, _ = self.world.winch_geometry([st])
                ap.preload_winch_hold(ws.force_N, ws.torque_Nm, ws.tension_N, st, length)
                self.autopilots.append(ap)
                continue
            ap = EmbeddedAutopilot(
                i, mass_kg=sc.vehicles.mass_kg, max_thrust_N=sc.vehicles.max_thrust_N,
                max_tilt_rad=math.radians(sc.vehicles.max_tilt_deg), offboard_rates_hz=AGENT_LINK_RATES_HZ,
                params=embedded_autopilot_params(sc), **common,
            )  # fmt: skip
            if airborne:
                ap.preload_hover(self.world.hover_force[i])
            self.autopilots.append(ap)
        # an airborne start's vehicles hover from the first step: each autopilot's first command now, not idle until
        # its first staggered tick (up to 1 / autopilot_rate_hz) and the pipeline's delay after it (the winch leader's
        # autopilot needs its winch state first: it runs on every step from the first)
        self.commands: list[VehicleCommand] = [
            ap.update(0.0, veh.state()) if airborne and not (self.winch and i == 0) else IDLE
            for i, (ap, veh) in enumerate(zip(self.autopilots, self.world.vehicles, strict=True))
        ]
        # what reaches the motors: PX4's staged controllers' delay (sim_bridge.command_pipeline); the winch leader is
        # no PX4 vehicle (its body carries winches PX4 cannot drive): its commands apply at once
        self.pipelines = [CommandPipeline(c, 0.0 if self.winch and i == 0 else o.command_delay_s)
                          for i, c in enumerate(self.commands)]  # fmt: skip

    # --- stepping -----------------------------------------------------------------------

    def _step_px4(self, k: int) -> None:
        """Lockstep: HIL_SENSOR at t, wait for every PX4's HIL_ACTUATOR_CONTROLS, then step t -> t + dt."""
        t = k * self.dt
        states = [v.state() for v in self.world.vehicles]
        pod = [self.world.payload_state()] if self.opts.payload_pod and self.hil.sensors_due(k) else []
        self.hil.exchange(k, t, states + pod)
        f_uav, f_pay, tension = self.world.cable_forces(states)
        for v, u, f in zip(self.world.vehicles, self.hil.controls[: len(states)], f_uav, strict=True):
            v.step_rotors(self.dt, u, f)
        self._payload_and_imu(t, f_pay)
        self._log(k, t, states, tension)

    def _payload_and_imu(self, t: float, f_pay) -> None:
        if self.world.spec is None:
            return
        self.world.step_payload(f_pay, self._winch_force)
        x = self.world.payload_x
        if self.imu is None or self._stream_out(t + self.dt):
            return
        self.imu.update(t + self.dt, x[:4], x[4:7], x[10:13], x[7:10], self.world.accel[3:])

    def _stream_out(self, t: float) -> bool:
        """Inside an injected payload-stream outage (``ServerOptions.stream_outages``, placed on the sim
        clock by ``_place_outages`` once the mission file is there)?"""
        if not self._outage_windows:
            return False
        out = any(a <= t < b for a, b in self._outage_windows)
        if out != self._in_outage:
            self._in_outage = out
            log.warning("payload stream %s at t = %.2f s (fault injection)", "stopped" if out else "resumed", t)
        return out

    def _mission_start(self) -> float | None:
        """The mission start (sim clock) from ``ServerOptions.mission_file``, None while it is not there."""
        try:
            w = read_mission_window(self.opts.mission_file)
        except ValueError:  # not ours to judge: the agents refuse it; the server keeps holding
            return None
        return None if w is None else w.mission_start_s

    def _place_outages(self) -> bool:
        """Read the mission start from ``ServerOptions.mission_file`` and put the outages on the sim clock;
        False while the file is not there yet.  Called from the run loop, outside the physics step."""
        o = self.opts
        start = self._mission_start()
        if start is None:
            return False
        self._outage_windows = [(start + a, start + a + d) for a, d in o.stream_outages]
        log.info("payload stream outages (sim clock): %s", self._outage_windows)
        return True

    def _step_pinned(self, k: int) -> None:
        """An airborne start waiting for its agents (issue 12 of 15): the system stays as it was set up -- the
        payload hanging still, the vehicles where they hover, the cables loaded -- while the clock, the
        autopilots' links and the payload stream go on (the stream reports the payload at rest).  No physics runs,
        so nothing sinks however long the agents take to connect; the autopilots run as usual on the held state (at
        their hover point with no motion: their integrators stay where the hover put them; their commands wait),
        so their controllers' clocks and inner loops carry on without a jump when the physics resumes."""
        t = k * self.dt
        n_ap = max(1, int(round(1.0 / (self.dt * self.opts.autopilot_rate_hz))))
        states = [v.state() for v in self.world.vehicles]
        if self.world.leader is not None:
            _, self._winch_length, rate = self.world.winch_geometry(states)
            self.autopilots[0].set_winch_state(self._winch_length, rate, self.winch_applied)
        _, _, tension = self.world.cable_forces(states)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.world.leader is not None):
                ap.poll(t)
                self.commands[i] = ap.update(t, states[i])
                self.pipelines[i].push(t, self.commands[i])
        x = self.world.payload_x
        if not self._stream_out(t + self.dt):
            self.imu.update(t + self.dt, x[:4], x[4:7], x[10:13], x[7:10], np.zeros(3))
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.world.leader is not None):
                ap.send_telemetry(t, states[i])
        self._log(k, t, states, tension)

    def step(self, k: int) -> None:
        if self.px4:
            self._step_px4(k)
            return
        if self._pinned:
            self._step_pinned(k)
            return
        t = k * self.dt
        n_ap = max(1, int(round(1.0 / (self.dt * self.opts.autopilot_rate_hz))))
        states = [v.state() for v in self.world.vehicles]
        # the autopilots run at their own rate, staggered over the steps so no step carries all of them
        if self.world.leader is not None:  # the winch encoders: lengths and rates before the autopilot runs
            rho_bar, self._winch_length, rate = self.world.winch_geometry(states)
            self.autopilots[0].set_winch_state(self._winch_length, rate, self.winch_applied)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.world.leader is not None):
                ap.poll(t)
                self.commands[i] = ap.update(t, states[i])
                self.pipelines[i].push(t, self.commands[i])
        f_uav, f_pay, tension = self.world.cable_forces(states)
        applied = [p.at(t) for p in self.pipelines]
        if self.world.leader is not None:
            c = applied[0]
            lam = c.winch_tension_N if c.motors_on and c.winch_tension_N is not None else np.zeros(3)
            self.winch_applied = np.maximum(lam, 0.0)  # a winch pulls only (as towing.step clips)
            self._winch_force = rho_bar * self.winch_applied[:, None]
            fw = -self._winch_force  # on the leader at its cable points
            self.world.vehicles[0].step(self.dt, c, fw.sum(axis=0), self.world.leader.attach_leader_m.T @ fw)
            f_uav = np.vstack([np.zeros((1, 3)), f_uav])
        for i, v in enumerate(self.world.vehicles):
            if i or self.world.leader is None:
                v.step(self.dt, applied[i], f_uav[i])
        self._payload_and_imu(t, f_pay)
        for i, ap in enumerate(self.autopilots):
            if (k + i) % n_ap == 0 or (i == 0 and self.world.leader is not None):
                ap.send_telemetry(t, states[i])
        self._log(k, t, states, tension)

    def _log(self, k: int, t: float, states, tension) -> None:
        every = max(1, int(round(1.0 / (self.dt * self.opts.truth_rate_hz))))
        if k % every:
            return
        self.truth.append(
            t_s=t,
            payload=self.world.payload_x.copy() if self.world.payload_x is not None else np.zeros(13),
            vehicle_pos=np.array([s.position_m for s in states]),
            vehicle_quat=np.array([s.quat_wxyz for s in states]),
            tension=np.zeros(len(states)) if tension is None else tension.copy(),
            force=np.array([c.force_N if c.motors_on else np.zeros(3) for c in self.commands]),
        )
        if self.world.leader is not None:
            self.truth.append(leader_body=self.world.vehicles[0].x.copy(), winch_tension=self.winch_applied.copy(),
                              winch_length=self._winch_length.copy())  # fmt: skip
        payload = None
        if self.world.payload_x is not None:
            x = self.world.payload_x
            payload = {"pl_pos": x[4:7], "pl_mrp": quat_to_mrp(x[:4] if x[0] >= 0 else -x[:4])}
        self.monitor.publish(t, payload, [s.position_m for s in states], self._health)

    # --- the loop -----------------------------------------------------------------------

    def stop(self) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        def handler(signum, _frame):
            log.info("signal %d: stopping", signum)
            self.stop()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def prepare(self) -> None:
        """What :meth:`run` does before its first step (for callers that step the server themselves)."""
        self._winch_force = np.zeros((3, 3))
        self.winch_applied = np.zeros(3)
        self._winch_length = np.zeros(3)
        self._health = {"rtf": 1.0, "lag_ms": 0.0}
        rigid_body.warm_up()
        towing.warm_up()

    def run(self) -> dict:
        self.prepare()
        self.step(0)  # compiles every kernel on the path before the clock starts
        # towline run's airborne start: held as set up until the mission starts (its file says when)
        self._pinned = self._pin_start
        if self._pinned:
            log.info("airborne start: the payload and the vehicles are held as set up until the mission starts")
        # the clock holds at 0 until every PX4 is connected (they all start from the same time)
        if self.px4 and not self.hil.wait_for_connections(self._stop.is_set):
            self.close()
            return self.stats.summary()
        # real-time loop: no automatic cyclic-GC pauses (the step allocates no reference cycles);
        # a young-generation collection runs at each statistics interval instead
        gc.freeze()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        pacer = Pacer(self.dt, self.stats, self.opts.realtime)  # step k is due at its start + k dt
        self._k = 1
        if self.opts.ready_file is not None:
            write_json_atomic(self.opts.ready_file, self.ready_info())  # towline run reads it once it exists
        try:
            self._loop(pacer)
        finally:
            if gc_was_enabled:
                gc.enable()
            pacer.finish(self._k)
            self.close()
        return self.stats.summary()

    def _loop(self, pacer: Pacer) -> None:
        """Steps 1, 2, ... until the duration or a stop, paced by ``pacer``; ``_k`` the steps done so far."""
        dt, end = self.dt, self.opts.duration_s
        next_stats = self.opts.stats_interval_s
        next_pin_check = 0.0 if self._pinned else None
        # injected stream outages wait for the mission file (towline run writes it): looked for twice a second
        next_outage_check = 0.0 if self.opts.stream_outages and self.opts.mission_file is not None else None
        k = self._k
        while not self._stop.is_set() and (end is None or k * dt < end - 1e-12):
            self.step(k)
            k = self._k = k + 1
            pacer.after_step(k)
            if next_pin_check is not None and k * dt >= next_pin_check:
                next_pin_check = self._check_unpin(k * dt)
            if next_outage_check is not None and k * dt >= next_outage_check:
                next_outage_check = None if self._place_outages() else next_outage_check + 0.5
            if k * dt >= next_stats:
                self._health = pacer.interval(k * dt)
                next_stats += self.opts.stats_interval_s
                self._report_refusals()
                self.truth.flush_chunk()
                gc.collect(0)

    def _check_unpin(self, t: float) -> float | None:
        """A held airborne start at sim time ``t``: released once its mission starts (None: no more checks), else
        when to look again (at the start once it is known and near, else in a tenth of a second)."""
        start = self._mission_start()
        if start is not None and t >= start - 1e-9:
            self._pinned = False
            self.stats.pinned_until_s = t
            log.info("mission start at t = %.2f s: the physics runs", t)
            return None
        return start if start is not None and start - t < 0.1 else t + 0.1

    def _report_refusals(self) -> None:
        """One warning per statistics interval in which the autopilots refused hostile or absurd traffic (what
        and how much), so a run under attack says so while it goes on, not only in sim_stats.json."""
        now: dict[str, int] = {}
        for ap in getattr(self, "autopilots", []):
            for key in ("out_of_range", "oversized", "rate_limited", "malformed", "nonfinite"):
                now[key] = now.get(key, 0) + ap.rejected.get(key, 0)
            for lk in ap.links:
                now["receive_budget_hits"] = now.get("receive_budget_hits", 0) + lk.budget_hits
                now["peers_refused"] = now.get("peers_refused", 0) + lk.peers_refused
        last = getattr(self, "_refusals_reported", {})
        grew = {k: v - last.get(k, 0) for k, v in now.items() if v > last.get(k, 0)}
        self._refusals_reported = now
        if grew:
            log.warning("autopilots refused in the last %.0f s: %s", self.opts.stats_interval_s,
                        ", ".join(f"{k} {v}" for k, v in sorted(grew.items())))  # fmt: skip

    def close(self) -> None:
        for ap in getattr(self, "autopilots", []):
            ap.close()
        if getattr(self, "hil", None) is not None:
            self.hil.close()
        self.monitor.close()
        if self.imu is not None:
            self.imu.close()
        if self.tlog is not None:  # first, so that its fate is in the statistics
            self.tlog.close()
            if self.tlog.error is not None:
                self._incomplete["telemetry.tlog"] = self.tlog.error
        self.truth.close()
        self._incomplete.update(self.truth.incomplete)
        out = self.opts.out_dir
        if out is not None:
            summary = self.stats.summary()
            summary["imu_sent"] = dict(self.imu.counters) if self.imu is not None else {}
            summary["autopilots"] = [
                {"rejected": dict(ap.rejected), "handler_errors": ap.handler_errors,
                 **{f"offboard_{name}": dict(f.counters) for name, f in (("fault", ap.offboard_link.fault),
                                                                         ("fault_out", ap.offboard_link.fault_out))
                    if f is not None}}
                for ap in getattr(self, "autopilots", [])
            ]  # fmt: skip
            if self.px4:
                summary["px4_hil"] = self.hil.counters()
            else:  # each vehicle's autopilot: modes flown, failsafes, what it rejected
                summary["autopilots"] = [ap.stats() for ap in self.autopilots]
            # what the output device refused (issue 15, class 9): the launcher fails the run on it
            summary["incomplete"] = dict(self._incomplete)
            try:
                write_json_atomic(out / "sim_stats.json", summary, indent=2)
            except OutputWriteError as e:
                log.error("%s", e)
