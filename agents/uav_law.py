"""One UAV's laws as its agent process runs them, pure apart from their own state: a leader's wrench from its
true error (2-3 / 4-1), a follower's own observer row (Prop 4-2.1 or 2-3.1, its own discrete integrator), the
cable law (Prop 5-2.1), the chapter 6 winch leader (Prop 6-3.1), and the safety limits and holds the agent
flies with.  The same functions as the lockstep study (``agents.laws``); no I/O (the process: ``agents.process``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agents.laws.setup import agent_layout, believed, build_laws, cable_agents, initial_guesses, reference_at
from agents.laws.towing import cable_commands
from agents.limits import limit_accel, track_accel
from towline.payload import E3
from towline.scenario import Scenario

MAX_OBSERVER_STEP_S = 0.05  # longer gaps (a stalled agent) are capped; the stream-loss failsafe covers real stalls


def leader_error(sc: Scenario, t_mission_s: float, changes, ref_origin_m, meas):
    """A leader's reference at ``t_mission_s`` (``reference_at`` with the live ``changes``), moved from the start
    pose to the shared frame by ``ref_origin_m``, and its true error e (6,) = [sigma - sigma_des; r - r_des]."""
    from agents.laws.consensus import Reference

    ref = reference_at(sc, t_mission_s, changes)
    ref = Reference(ref.sigma, ref.R, ref.r + ref_origin_m)
    return ref, np.concatenate([meas.sigma - ref.sigma, meas.position_m - ref.r])


class AgentLaw:
    """The laws of one UAV row: a leader (its true error from the reference) or a
    follower (its own observer), then the cable law. Pure apart from its own state."""

    actuators = None  # no actuator stream besides the acceleration setpoints (``WinchAgentLaw`` has one)
    needs_attitude = False  # the vehicle's own attitude is not an input (``WinchAgentLaw``'s is)

    def __init__(self, sc: Scenario, uav: int):
        sc = believed(sc)  # the payload as this agent's model has it (scenario model_error; the truth otherwise)
        self.sc = sc
        self.mass_kg = sc.vehicles.mass_kg
        lay = agent_layout(sc)
        self.row = uav
        self.is_leader = uav in set(lay.leader_rows.tolist())
        laws = build_laws(sc)
        self.laws = laws
        self.ca = cable_agents(sc, rows=[uav])
        self.observer = None
        self.state = None
        self._t_last = None
        self.reference_changes: list = []  # leaders: live changes from the GCS, on the mission clock
        # references are relative to the start pose (DESIGN.md): airborne, the payload starts
        # hanging at start_altitude_m above the shared origin; a ground start's lift-off hover pose is
        # start_altitude_m above where the payload lay (set by the ground start from the payload stream)
        self.ref_origin_m = np.array([0.0, 0.0, -sc.scenario.start_altitude_m])
        if not self.is_leader:
            j = int(np.flatnonzero(lay.follower_rows == uav)[0])
            self.follower_index = j
            self.observer = observer_row(laws.observer, j)

    def warm_up(self) -> None:
        """Run the laws once on a level payload at rest so every compiled kernel is built (or
        loaded from numba's cache) before the vehicle is flown: a first compile takes seconds
        and must not stall the control loop."""
        from towline.measurement import PayloadMeasurement

        z = np.zeros(3)
        meas = PayloadMeasurement(0.0, z, np.eye(3), z, z, z, z, z)
        start = self.ca.model.attachment_m[self.row] + np.array([0.0, 0.0, -1.0])
        saved = (self.state, self._t_last)
        self.start(meas)
        self.force(0.0, meas, 0.01, start, z)
        self.state, self._t_last = saved

    def start(self, meas) -> None:
        """Observers start with the mission, initialised as the scenario says (C-1)."""
        self._t_last = meas.t_s
        if self.observer is not None:
            guess = initial_guesses(self.sc, meas.position_m, meas.nu)
            j = self.follower_index
            g = type(guess)(*(a[j : j + 1] for a in guess))
            self.state = self.observer.init_state(meas, g)

    def force(self, t_mission_s: float, meas, dt: float, uav_pos, uav_vel) -> tuple[np.ndarray, np.ndarray]:
        """F (3,) world on the UAV body and the 6-vector estimate e (for the monitor).

        The observer advances by the stream-clock time since its last step (not the nominal
        period): a late or skipped tick must not make the estimate lose time."""
        if self.observer is not None:
            elapsed = dt if self._t_last is None else meas.t_s - self._t_last
            self._t_last = meas.t_s
            if elapsed > 0.0:
                self.state = self.observer.step(self.state, meas, min(elapsed, MAX_OBSERVER_STEP_S))
            e = self.observer.estimate6(self.state)
            rate = self.observer.control_inputs(self.state, meas).rate6
            rate = rate.reshape(1, 6)
        else:
            e = leader_error(self.sc, t_mission_s, self.reference_changes, self.ref_origin_m, meas)[1][None]
            rate = meas.nu[None]
        cc = cable_commands(
            self.ca, meas.R, meas.sigma, meas.nu, meas.position_m, e, rate, uav_pos[None], uav_vel[None]
        )
        return cc.force_N[0], e[0]


class WinchAgentLaw:
    """The chapter 6 winch leader (vehicle 0, issue 5): Prop 6-3.1 (``agents.laws.winch``) from the payload
    measurement and its own body state, as ``AgentLaw`` offers it to the mission loop.  ``force`` returns the
    body force ``F_l`` (6-15, world, gravity excluded: the loop sends ``a = F_l / m_l + g e3``) and keeps the
    torque (6-16) and the winch tensions (6-14) in ``actuators`` for the loop's SET_ACTUATOR_CONTROL_TARGET
    (``towline.winch_link``).  Its attitude and body rates come from ``attitude`` (q (4,) FRD -> NED,
    Omega (3,) rad/s body), which the mission sets from the vehicle's ATTITUDE_QUATERNION before each step."""

    is_leader = True
    needs_attitude = True

    def __init__(self, sc: Scenario):
        from agents.laws.winch import build_winch_leader

        self.sc = believed(sc)
        self.law = build_winch_leader(self.sc)
        self.mass_kg = self.sc.winch_leader.mass_kg
        self.reference_changes: list = []
        self.ref_origin_m = np.array([0.0, 0.0, -sc.scenario.start_altitude_m])
        self.attitude: tuple[np.ndarray, np.ndarray] | None = None  # (q (4,) FRD -> NED, Omega (3,) rad/s body)
        self.actuators: tuple[np.ndarray, np.ndarray] | None = None  # (torque N m body, tensions N)

    def warm_up(self) -> None:
        """The IKP of the references (the start and the step) solved before flying: each takes ~0.1 s."""
        from agents.laws.winch import hover_command

        hover_command(self.law)
        self.law.ikp(reference_at(self.sc, self.sc.reference.step_time_s).R)

    def start(self, meas) -> None:
        pass  # no observer

    def force(self, t_mission_s: float, meas, dt: float, pos, vel) -> tuple[np.ndarray | None, np.ndarray]:
        from agents.laws.winch import LeaderBodyState

        att = self.attitude
        ref, e = leader_error(self.sc, t_mission_s, self.reference_changes, self.ref_origin_m, meas)
        if att is None:  # no attitude yet: nothing to send (the vehicle holds)
            self.actuators = None
            return None, e
        cmd = self.law.command(LeaderBodyState(att[0], pos, att[1], vel), meas, ref)
        self.actuators = (cmd.torque_Nm, cmd.tension_N)
        return cmd.force_N, e


def observer_row(obs, j: int):
    """The observer of follower j alone (its gains' row): what its own process runs."""
    kw = {}
    for name, val in vars(obs).items():
        if isinstance(val, np.ndarray) and val.ndim == 2:
            kw[name] = val[j : j + 1]
    return replace(obs, **kw)


# the leader-loss hold's position loop: PX4's defaults as a cascade, P = MPC_XY_P / MPC_Z_P (0.95, 1.0) times the
# velocity loop's MPC_XY/Z_VEL_P_ACC (1.8, 4.0), D = the velocity loop's gain
HOLD_KP_S2 = np.array([0.95 * 1.8, 0.95 * 1.8, 1.0 * 4.0])
HOLD_KD_S = np.array([1.8, 1.8, 4.0])


def loaded_hold(law: AgentLaw, meas, uav_pos, m: float, g: float) -> tuple[np.ndarray, np.ndarray]:
    """A UAV agent's hold (a follower after a leader loss; any UAV agent after a payload-stream loss): where to
    stay (``uav_pos``, shared NED) and the acceleration its own cable law commands for the payload at rest where
    it is now with no error (Prop 5-2.1 with e = 0, nu = 0: its share of the gravity compensation at the current
    attitude, 2-25, through its cable), the feed-forward of its ``track_accel`` hold. Through the mission's
    acceleration setpoints (not a position setpoint) because, measured, a position setpoint with this
    feed-forward doubled the follower's thrust and lifted the payload 0.9 m (the autopilot's frozen velocity
    integrator added the share again); PX4's own hold (no feed-forward) let it sink 0.8 m."""
    z6 = np.zeros((1, 6))
    cc = cable_commands(law.ca, meas.R, meas.sigma, np.zeros(6), meas.position_m, z6, z6, uav_pos[None],
                        np.zeros((1, 3)))  # fmt: skip
    a_ff = cc.force_N[0] / m + g * E3
    if not np.all(np.isfinite(a_ff)):
        a_ff = np.zeros(3)  # a zero acceleration setpoint: the autopilot's hover
    return np.asarray(uav_pos, dtype=float).copy(), a_ff


def hold_accel(hold_sp, uav_pos, uav_vel, g: float, max_thrust_accel: float, max_tilt_deg: float) -> np.ndarray:
    """One tick of a ``loaded_hold`` ``hold_sp`` (position shared NED, feed-forward): PX4's position-loop gains
    about the held point, its feed-forward, the mission's limits; the acceleration setpoint to send."""
    a = track_accel(hold_sp[1], hold_sp[0], np.zeros(3), uav_pos, uav_vel, HOLD_KP_S2, HOLD_KD_S)
    return limit_accel(a, g, max_thrust_accel, max_tilt_deg)
