"""The simulated world of a SITL run (``sim_bridge.server``): the payload rigid body (A-30) with its ground
contact, the vehicles (point masses or JSBSim multirotors) where the scenario starts them, the elastic cables
between them (``sim_bridge.physics.towing``'s taut/slack spring-dampers), and the chapter 6 winch leader's body
with its three winch cables (vehicle 0).  The server steps it; this module says how it is laid out and how the
payload moves under the forces on it."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from sim_bridge.physics import rigid_body, towing
from sim_bridge.server_options import JSBSIM_DT_S, ServerOptions
from sim_bridge.vehicles import PointVehicle, VehicleState
from towline.attitude import dcm_to_quat, quat_to_dcm, rpy_deg_to_dcm
from towline.cables import hover_attachment_forces, mu_for_cable_angle
from towline.payload import E3, PayloadModel, disc_attachment_points, rim_points
from towline.scenario import Scenario
from towline.winch_geometry import leader_body_from_scenario
from towline.winch_link import BODY_MAX_FORCE_N, TORQUE_SCALE_NM

Array = NDArray[np.float64]


GROUND_STIFFNESS_N_M = 2e4  # per payload contact point, for the C-1 payload (10 kg); scaled with the payload mass:
GROUND_DAMPING_N_S_M = 600.0  # the contact's eigenvalues then stay those of C-1, inside RK4's stability at dt = 2 ms
GROUND_CONTACT_MASS_KG = 10.0  # (unscaled, a 2 kg payload's damping pole -2400 1/s diverges at 2 ms steps)
PAYLOAD_CONTACT_POINTS = 8


def vehicle_spacing(count: int) -> Array:
    """Free flight: the vehicles side by side along east, 2 m apart, centred on the origin."""
    east = 2.0 * (np.arange(count) - (count - 1) / 2.0)
    return np.stack([np.zeros(count), east, np.zeros(count)], axis=-1)


def ground_start_positions(attach_m: Array, cable_length_m: float) -> Array:
    """Where a ground start lays the single-cable vehicles (n, 3): 0.6 cable lengths radially out from their
    attachment points ``attach_m`` (n, 3) of the payload lying on the ground, on the ground, cables slack."""
    radial = attach_m - attach_m.mean(axis=0)
    radial[:, 2] = 0.0
    radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
    pos = attach_m + 0.6 * cable_length_m * radial
    pos[:, 2] = 0.0
    return pos


class World:
    """The bodies of a run as the scenario starts them: ``vehicles`` (the winch leader's body first when there is
    one), ``payload_x`` (13,) as ``rigid_body`` (None in free flight), the cables' ``spec``, each vehicle's
    ``hover_force`` (N, world, gravity excluded) at its start, and the payload's contact points."""

    def __init__(self, sc: Scenario, opts: ServerOptions, airframe: dict):
        self.sc, self.opts, self.dt = sc, opts, sc.rates.physics_dt_s
        self._airframe = airframe  # PX4 mode: the rotor geometry PX4 mixes with (sim_bridge.hil_fleet)
        self.winch = sc.payload.present and sc.agents.leader_kind == "winch"
        self.hover_force: list[Array] = []
        self.leader = None  # the chapter 6 winch leader body's spec (towline.winch_geometry.LeaderBodySpec), vehicle 0
        self.payload_damping = 0.0
        self.accel = np.zeros(6)  # the payload's last step's acceleration (body rates' and CoG's), for its IMU
        self.spec = None
        self.payload_x = None
        if sc.free_flight:
            h = sc.scenario.start_altitude_m if sc.scenario.start == "airborne" else 0.0
            starts = vehicle_spacing(sc.vehicles.count) + np.array([0.0, 0.0, -h])
            self.vehicles = [self.make_vehicle(p, np.zeros(3)) for p in starts]
            self.hover_force = [np.array([0.0, 0.0, -sc.vehicles.mass_kg * sc.payload.gravity_m_s2])] * len(starts)
            return
        self._build_towing()
        # a PX4 sensor pod's mounting on the payload (payload_state): R_BS, and r (3,) m body FRD
        self._pod_R_BS = rpy_deg_to_dcm(sc.payload.sensor_mount_rpy_deg)
        self._pod_r = np.asarray(sc.payload.sensor_lever_arm_m, dtype=float)
        self._inertia_inv = np.linalg.inv(self.model.inertia_kgm2)

    def make_vehicle(self, position: Array, velocity: Array, yaw: float = 0.0):
        v = self.sc.vehicles
        if self.opts.vehicle == "jsbsim":
            from sim_bridge.physics.jsbsim_vehicle import JsbsimVehicle

            sc = self.sc.scenario
            return JsbsimVehicle(
                mass_kg=v.mass_kg, inertia_kgm2=v.inertia_kgm2, max_thrust_N=v.max_thrust_N,
                max_tilt_rad=math.radians(v.max_tilt_deg), position_m=position, yaw_rad=yaw,
                dt_s=JSBSIM_DT_S if self.dt % JSBSIM_DT_S < 1e-12 else self.dt,
                seed=sc.seed, origin_lat_deg=sc.origin_lat_deg, origin_lon_deg=sc.origin_lon_deg,
                gravity_m_s2=self.sc.payload.gravity_m_s2, **self._airframe,
            )  # fmt: skip
        return PointVehicle(
            mass_kg=v.mass_kg, max_thrust_N=v.max_thrust_N, max_tilt_rad=math.radians(v.max_tilt_deg),
            position_m=position, velocity_m_s=velocity, yaw_rad=yaw, gravity_m_s2=self.sc.payload.gravity_m_s2,
        )  # fmt: skip

    def _build_towing(self) -> None:
        sc, p, c = self.sc, self.sc.payload, self.sc.cables
        h = sc.scenario.start_altitude_m if sc.scenario.start == "airborne" else 0.0
        # single-cable attachment points: every agent on the rim (chapter 5 layout); with the winch leader (its own
        # three cables) the followers at the C-1 points (agents.laws.setup.agent_layout)
        if self.winch:
            n = sc.agents.n_followers
            attach = disc_attachment_points(n, p.radius_m, np.array(p.cog_offset_m), sc.agents.attachment_slots or None)
        else:
            n = sc.agents.n_agents
            attach = rim_points(n, p.radius_m, np.array(p.cog_offset_m))
        self.model = PayloadModel(p.mass_kg, np.diag(p.inertia_kgm2), attach, p.gravity_m_s2)
        self.spec = towing.TowingSpec(
            payload=self.model, uav_mass_kg=np.full(n, sc.vehicles.mass_kg), cable_length_m=np.full(n, c.length_m),
            cable_model="elastic", stiffness_N_m=c.stiffness_N_m, damping_N_s_m=c.damping_N_s_m,
        )  # fmt: skip
        ring = disc_attachment_points(PAYLOAD_CONTACT_POINTS - 1, p.radius_m, np.array(p.cog_offset_m))
        self.contact_m = np.vstack([ring, np.zeros((1, 3))])  # rim points and the CoG
        self._contact_reach_m = float(np.linalg.norm(self.contact_m, axis=-1).max()) + 0.01
        x = np.zeros(rigid_body.STATE_SIZE)
        x[0] = 1.0
        x[4:7] = [0.0, 0.0, -h]
        # SITL starts at rest: the vehicles hold for seconds before the mission, so an initial
        # payload twist (C-2) would have decayed by then; the studies apply it at t = 0
        self.payload_x = x
        self.ref_origin = x[4:7].copy()  # references are relative to the start pose (DESIGN.md)
        pos, vel = self._vehicle_starts(attach)
        self.vehicles = [self.make_vehicle(pos[i], vel[i]) for i in range(n)]
        if self.winch:  # issue 5: the leader body, vehicle 0, hovers over the payload (its law's IKP)
            from sim_bridge.vehicles import LeaderBodyVehicle

            ws = self.opts.winch_start
            self.leader = leader_body_from_scenario(sc)
            xl = np.array(ws.state, dtype=float)
            xl[4:7] += x[4:7]
            # the external payload damping of 6-13: the leader alone (6-5-1); 6-5-2 removes it with followers
            self.payload_damping = sc.winch_leader.payload_damping if not n else 0.0
            self.vehicles.insert(0, LeaderBodyVehicle(
                self.leader.mass_kg, self.leader.inertia_kgm2, xl, BODY_MAX_FORCE_N, TORQUE_SCALE_NM, p.gravity_m_s2,
            ))  # fmt: skip
            self.hover_force.insert(0, np.array(ws.force_N, dtype=float))

    def _vehicle_starts(self, attach: Array) -> tuple[Array, Array]:
        """The single-cable vehicles' start positions and velocities (n, 3) and their ``hover_force``: airborne,
        where their cables hold the payload at rest (stretched by the tension); on the ground, landed beside their
        attachment points, cables slack."""
        sc, c, x = self.sc, self.sc.cables, self.payload_x
        n, g = len(attach), sc.payload.gravity_m_s2
        if sc.scenario.start == "airborne":
            if self.winch:  # the followers' share of the laws' equilibrium (the caller's, as the leader's start)
                F = np.array(self.opts.winch_start.follower_force_N, dtype=float).reshape(n, 3)
            else:
                mu = mu_for_cable_angle(sc.payload.mass_kg, g, attach, c.angle_deg, c.lean)
                F = hover_attachment_forces(self.model, mu)
            lam = np.linalg.norm(F, axis=-1)
            eta = F / lam[:, None]
            stretch = lam / c.stiffness_N_m
            pos = x[4:7] + attach + (c.length_m + stretch)[:, None] * eta
            vel = np.tile(x[10:13], (n, 1)) + np.cross(x[7:10], attach)
            self.hover_force = [lam[i] * eta[i] - sc.vehicles.mass_kg * g * E3 for i in range(n)]
            return pos, vel
        self.hover_force = [np.array([0.0, 0.0, -sc.vehicles.mass_kg * g])] * n
        return ground_start_positions(attach, c.length_m), np.zeros((n, 3))

    # --- the forces and the payload's step ------------------------------------------------

    def winch_geometry(self, states):
        """The winch leader's cables at the current payload and leader states: (unit directions rho_bar (3, 3)
        world, payload point -> leader point, i.e. the force per newton of tension on the payload; lengths (3,) m;
        their rates (3,) m/s)."""
        x, sl = self.payload_x, states[0]
        return towing.winch_cables(
            self.leader, x[:4], x[4:7], x[7:10], x[10:13], sl.quat_wxyz, sl.position_m, sl.omega_rad_s,
            sl.velocity_m_s, np.ones(3),
        )  # fmt: skip

    def cable_forces(self, states):
        """(forces on the UAVs (n, 3), on the payload's attachment points (n, 3) or None, tensions or None)."""
        if self.spec is None:
            return np.zeros((len(self.vehicles), 3)), None, None
        x = self.payload_x
        if self.leader is not None:  # the single-cable vehicles come after the leader body
            states = states[1:]
        pos = np.array([s.position_m for s in states]).reshape(-1, 3)
        vel = np.array([s.velocity_m_s for s in states]).reshape(-1, 3)
        return towing.cable_forces_elastic(self.spec, x[:4], x[4:7], x[7:10], x[10:13], pos, vel)

    def payload_state(self) -> VehicleState:
        """What a PX4 sensor pod on the payload feels (``sim_bridge.px4_hil``, the field rehearsal's pod), mounted
        as the scenario says (``payload.sensor_mount_rpy_deg``: its FRD axes in the payload's, R_BS;
        ``payload.sensor_lever_arm_m``: its place r from the payload's body origin, body axes), the inverse of
        what ``towline payload-node`` undoes: R_NS = R_NB R_BS, p_S = p + R_NB r, v_S = v + R_NB (w x r),
        a_S = a + R_NB (dw x r + w x (w x r)), w_S = R_BS^T w (``sim_bridge.px4_hil`` differentiates the
        velocity for its accelerometer; a_S is its first sample's)."""
        x = self.payload_x
        R_NB, R_BS, r = quat_to_dcm(x[:4]), self._pod_R_BS, self._pod_r
        w, dw = x[7:10], self.accel[:3]
        return VehicleState(
            x[4:7] + R_NB @ r, x[10:13] + R_NB @ np.cross(w, r), dcm_to_quat(R_NB @ R_BS), R_BS.T @ w,
            self.accel[3:] + R_NB @ (np.cross(dw, r) + np.cross(w, np.cross(w, r))),
            landed=bool(x[6] > -self._contact_reach_m),
        )  # fmt: skip

    def step_payload(self, f_pay: Array, winch_force: Array) -> None:
        """One RK4 step of the payload under its cables' forces ``f_pay`` (n, 3) at the attachment points, the
        winch cables' ``winch_force`` (3, 3) at theirs (the winch leader), the 6-13 external damping and the ground
        contact at its rim points and CoG; ``accel`` is the step's acceleration afterwards."""
        x = self.payload_x
        R_pts = self.contact_m
        A = self.model.attachment_m.T @ f_pay
        f = f_pay.sum(axis=0)
        tau = np.zeros(3)
        if self.leader is not None:  # the winch cables at their payload points, and the 6-13 external damping
            A = A + self.leader.attach_payload_m.T @ winch_force
            f = f + winch_force.sum(axis=0) - self.payload_damping * x[10:13]
            tau = -self.payload_damping * x[7:10]
        if x[6] > -self._contact_reach_m:  # near the ground: contact forces at the rim points and the CoG
            R = quat_to_dcm(x[:4])
            pw = R_pts @ R.T + x[4:7]
            vw = x[10:13] + np.cross(R @ x[7:10], R_pts @ R.T)
            pen = pw[:, 2]
            on = pen > 0.0
            if on.any():
                f_ground = np.zeros_like(pw)
                scale = self.model.mass_kg / GROUND_CONTACT_MASS_KG
                fn = scale * (GROUND_STIFFNESS_N_M * pen[on] + GROUND_DAMPING_N_S_M * vw[on, 2])
                f_ground[on, 2] = -np.maximum(fn, 0.0)
                f_ground[on, :2] = -scale * GROUND_DAMPING_N_S_M * vw[on, :2]
                A = A + R_pts.T @ f_ground
                f = f + f_ground.sum(axis=0)
        self.accel = np.zeros(6)
        self.payload_x = rigid_body.rk4_step(
            x, tau, f, A, self.model.inertia_kgm2, self._inertia_inv, self.model.mass_kg,
            self.model.gravity_m_s2, self.dt, 1, self.accel,
        )  # fmt: skip
