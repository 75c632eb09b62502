"""A 6-DoF quad-x multirotor in JSBSim, with the inner loops a real autopilot runs.

``JsbsimVehicle`` implements the ``sim_bridge.vehicles`` interface (``mass_kg``, ``max_thrust_N``,
``max_tilt_rad``, ``state()``, ``step(dt_s, cmd, external_force_N)``) on a JSBSim model
(``sim_bridge/models/towline_quad/towline_quad.xml``): JSBSim integrates the rigid body under four rotor thrusts and
rotor drag torques (external reactions, BODY frame), the cable force (external reaction, LOCAL = NED frame, at the
CoG), gravity, a linear drag against its atmosphere's wind and turbulence, and four contact feet.  The autopilot
inner loops below are ours; they run once per JSBSim step (``dt_s``, default 1 ms = 1 kHz).

Inner loops: ``sim_bridge.physics.inner_loops`` (gains ``InnerLoopGains``; one numba kernel, ``rate_control``, per
JSBSim step).

Rotors, PX4 quad-x numbering (``CA_ROTOR<i>`` of airframes 10015_gazebo-classic_iris / 10016_none_iris = PX4 motor
i+1 = ``HIL_ACTUATOR_CONTROLS.controls[i]``), ``a = arm_length_m / sqrt(2)``, body FRD:

    index  position (x, y)   where        spin seen from above   drag-torque reaction on the body (FRD z)
    0      (+a, +a)          front right  CCW                    +km T  (yaws the nose right)
    1      (-a, -a)          rear left    CCW                    +km T
    2      (+a, -a)          front left   CW                     -km T
    3      (-a, +a)          rear right   CW                     -km T

    PX4's ``CA_ROTOR<i>_KM`` is positive for CCW rotors and its yaw torque is ``KM T`` about body +z (down): the drag
    of a CCW rotor turns the body clockwise seen from above, i.e. positive yaw.  To yaw right the CCW pair (0, 1)
    speeds up.  (The comment in px4-jsbsim-bridge's quadrotor_x model, "front and rear motors spin clockwise", is
    stale; its torque signs +1, +1, -1, -1 agree with this table.)  ``step_rotors`` takes PX4's normalised motor
    outputs in this order: rotor thrust ``u_i max_thrust_N / 4`` (linear, PX4's THR_MDL_FAC = 0), then the lag.

Frames and units
    World NED about the shared scenario origin, body FRD, quaternions Hamilton ``(w, x, y, z)`` body -> NED; the
    position is the CoG's.  JSBSim works in ft, slug, lbf; every value crosses with an explicit factor (``FT``,
    ``LBF``, ``SLUG_FT2``).  An external force's ``magnitude`` is in lbf whatever a ``unit`` attribute says: the
    rotors' are written in lbf; the cable's is fixed at 1/4.448 so its ``x, y, z`` take newtons.
    Planet (model file): a non-rotating sphere of radius ``towline.geo.EARTH_RADIUS_M`` with ``g = gravity_m_s2``
    at the surface, so JSBSim's gravity is the agents' 9.81 (it falls as 1/r^2: -3e-5 m/s^2 at 10 m, 1.5 mm in 10 s
    of open-loop hover).  Position: flat earth about the origin, exactly ``towline.geo``'s mapping on that sphere,
    ``north = (lat - lat0) R``, ``east = (lon - lon0) R cos(lat0)``, ``down = -h`` (JSBSim's ground is its sea
    level; the origin altitude only offsets what a server reports).  Velocities are JSBSim's local NED ones.
    Attitude: ``q = q_z(psi) q_y(theta) q_x(phi)`` from JSBSim's ZYX Euler angles (local NED -> body), checked
    against JSBSim's own Tl2b matrix in the tests; scalar part kept >= 0.  The ground is ``z = 0``; the feet are
    ``GEAR_HEIGHT_M`` below the CoG, so a landed vehicle reports ``z ~ -0.049`` m, and one built with
    ``position_m[2] > -GEAR_HEIGHT_M`` starts landed, resting on its feet.

Performance: cached property nodes (``FGPropertyManager.get_node``, bound getters/setters), one numba kernel on two
float64 arrays, no per-substep allocation: a 1 ms step costs ~7 us (JSBSim's run ~3.6 us), ``state()`` ~3.5 us
(``benchmarks/jsbsim_vehicles.py``).  JSBSim's debug level is a process-wide static, set to 0 (silent) here.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import jsbsim
import numpy as np

from sim_bridge.physics.inner_loops import (
    MODE_ATTITUDE,
    MODE_FORCE,
    MODE_OFF,
    MODE_RATES,
    MODE_ROTORS,
    NP,
    NS,
    P_A,
    P_ALPHA,
    P_DT,
    P_G,
    P_ILIM,
    P_ITHR,
    P_J,
    P_KATT,
    P_KD,
    P_KI,
    P_KM,
    P_KP,
    P_MASS,
    P_N2LBF,
    P_RMAX,
    P_TMAX,
    P_YAWW,
    ROTOR_X,
    ROTOR_Y,
    S_F,
    S_FIRST,
    S_MODE,
    S_OUT,
    S_QD,
    S_QSP,
    S_RCMD,
    S_ROT,
    S_RSP,
    S_TAU,
    S_THR,
    S_TSP,
    S_WARM,
    S_YAW,
    InnerLoopGains,
    quat_from_euler,
    rate_control,
)
from sim_bridge.vehicles import GRAVITY_M_S2, Array, VehicleCommand, VehicleState, limit_force
from towline.geo import EARTH_RADIUS_M

FT = 0.3048  # m per ft
LBF = 4.4482216152605  # N per lbf
SLUG_FT2 = LBF * FT  # kg m^2 per slug ft^2  (1 slug ft^2 = 1.35582 kg m^2)
MODEL_DIR = Path(__file__).parent.parent / "models"
MODEL_NAME = "towline_quad"
GEAR_HEIGHT_M = 0.05  # feet below the CoG (the model file's contact points)
_FOOT_SPRING_N_M = 2500.0  # per foot for 1 kg (scaled with the mass)
_FOOT_DAMPING_N_S_M = 50.0
_DEFAULT_KM_M = 0.016
_DEFAULT_DRAG = 0.1

# --- the model file ------------------------------------------------------------------------------------------------


def _model_text(mass_kg: float, inertia_kgm2, gravity_m_s2: float) -> str | None:
    """The aircraft file for these parameters, or None when the shipped file already has them."""
    shipped = (1.0, (0.062, 0.062, 0.125), GRAVITY_M_S2)
    if (mass_kg, tuple(inertia_kgm2), gravity_m_s2) == shipped:
        return None
    tree = ET.parse(MODEL_DIR / MODEL_NAME / f"{MODEL_NAME}.xml")
    root = tree.getroot()
    mb = root.find("mass_balance")
    mb.find("emptywt").text = f" {mass_kg!r} "
    for tag, value in zip(("ixx", "iyy", "izz"), inertia_kgm2, strict=True):
        mb.find(tag).text = f" {float(value) / SLUG_FT2!r} "  # the file's unit is SLUG*FT2
    r_ft = EARTH_RADIUS_M / FT
    root.find("planet").find("GM").text = f" {gravity_m_s2 / FT * r_ft * r_ft!r} "
    for contact in root.find("ground_reactions").findall("contact"):
        contact.find("spring_coeff").text = f" {_FOOT_SPRING_N_M * mass_kg!r} "
        contact.find("damping_coeff").text = f" {_FOOT_DAMPING_N_S_M * mass_kg!r} "
    return ET.tostring(root, encoding="unicode")


def _quiet() -> None:
    # JSBSim's debug level is a process-wide static: 0 = no start-up banner nor model echo.
    jsbsim.FGJSBBase().debug_lvl = 0


def _load_fdm(mass_kg: float, inertia_kgm2, gravity_m_s2: float) -> jsbsim.FGFDMExec:
    _quiet()
    text = _model_text(mass_kg, inertia_kgm2, gravity_m_s2)
    if text is None:
        fdm = jsbsim.FGFDMExec(str(MODEL_DIR))
        ok = fdm.load_model_with_paths(MODEL_NAME, str(MODEL_DIR), str(MODEL_DIR), str(MODEL_DIR), True)
    else:
        tmp = tempfile.mkdtemp(prefix="towline_jsbsim_")
        try:
            os.makedirs(os.path.join(tmp, MODEL_NAME))
            with open(os.path.join(tmp, MODEL_NAME, f"{MODEL_NAME}.xml"), "w", encoding="utf-8") as f:
                f.write(text)
            fdm = jsbsim.FGFDMExec(tmp)
            ok = fdm.load_model_with_paths(MODEL_NAME, tmp, tmp, tmp, True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if not ok:
        raise RuntimeError(f"JSBSim could not load {MODEL_DIR / MODEL_NAME}")
    fdm.disable_output()
    return fdm


# --- the vehicle ---------------------------------------------------------------------------------------------------


def _check_arguments(**ok: bool) -> None:
    """A ValueError naming every argument of ``JsbsimVehicle`` whose check (``name=condition``) failed."""
    bad = [k for k, good in ok.items() if not good]
    if bad:
        raise ValueError(f"JsbsimVehicle: invalid {', '.join(bad)}")


class JsbsimVehicle:
    """A JSBSim quad-x with PX4-like inner loops (module docstring).  Interface of ``sim_bridge.vehicles``.

    ``position_m`` is the initial CoG position (world NED, m; ground at z = 0: with ``z > -GEAR_HEIGHT_M`` it starts
    landed), ``yaw_rad`` its heading.  ``dt_s`` is JSBSim's own step; ``step`` takes any multiple of it.
    ``wind_m_s`` (NED, the air's velocity) and turbulence are JSBSim's atmosphere: ``turbulence_w20_m_s`` > 0
    switches on JSBSim's MIL-F-8785C turbulence (``turbulence_model`` "milspec" or "tustin"), ``w20`` being the wind
    speed at 20 ft that scales it (light ~7.7 m/s, moderate ~15, severe ~23), ``turbulence_severity`` the
    probability-of-exceedance index 1..7 that matters above 1000 ft.  The turbulence is frozen-field (Dryden time
    constants L/V): it needs airspeed, i.e. a mean wind or motion.  ``seed`` seeds JSBSim's random generators.
    ``drag_N_s_m``: linear drag against the air velocity, isotropic (0 = none).
    ``rotor_km_m``: rotor drag torque / thrust.  ``rotor_positions_m``: (4, 2) body FRD (x, y) of the rotors in
    PX4 order (default: the symmetric X of ``arm_length_m``); a PX4 airframe's ``CA_ROTOR<i>_PX/PY`` where PX4 mixes
    (``step_rotors``) -- our own mixer in ``step`` assumes the symmetric X.
    ``origin_lat_deg/lon_deg``: the scenario origin (``position_m``
    is relative to it).  ``gravity_m_s2``: the planet's surface gravity.
    """

    def __init__(
        self,
        mass_kg: float = 1.0,
        inertia_kgm2=(0.062, 0.062, 0.125),
        arm_length_m: float = 0.225,
        max_thrust_N: float = 30.0,
        max_tilt_rad: float = math.radians(45.0),
        motor_time_constant_s: float = 0.02,
        rotor_km_m: float = _DEFAULT_KM_M,
        position_m=(0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        dt_s: float = 0.001,
        wind_m_s=(0.0, 0.0, 0.0),
        turbulence_w20_m_s: float = 0.0,
        turbulence_severity: int = 3,
        turbulence_model: str = "milspec",
        seed: int = 0,
        *,
        origin_lat_deg: float = 52.0,
        origin_lon_deg: float = 4.37,
        drag_N_s_m: float = _DEFAULT_DRAG,
        gravity_m_s2: float = GRAVITY_M_S2,
        gains: InnerLoopGains | None = None,
        rotor_positions_m=None,
    ) -> None:
        inertia = tuple(float(v) for v in inertia_kgm2)
        _check_arguments(
            mass_kg=mass_kg > 0, inertia_kgm2=len(inertia) == 3 and min(inertia) > 0, arm_length_m=arm_length_m > 0,
            max_thrust_N=max_thrust_N > 0, max_tilt_rad=0 < max_tilt_rad <= math.pi / 2,
            motor_time_constant_s=motor_time_constant_s > 0, rotor_km_m=rotor_km_m > 0, dt_s=0 < dt_s <= 0.01,
            turbulence_w20_m_s=turbulence_w20_m_s >= 0, turbulence_severity=1 <= int(turbulence_severity) <= 7,
            turbulence_model=turbulence_model in ("milspec", "tustin"), drag_N_s_m=drag_N_s_m >= 0,
            gravity_m_s2=gravity_m_s2 > 0, origin_lat_deg=-89.0 <= origin_lat_deg <= 89.0,
        )  # fmt: skip
        self.mass_kg = float(mass_kg)
        self.max_thrust_N = float(max_thrust_N)
        self.max_tilt_rad = float(max_tilt_rad)
        self.inertia_kgm2 = inertia
        self.arm_length_m = float(arm_length_m)
        self.motor_time_constant_s = float(motor_time_constant_s)
        self.rotor_km_m = float(rotor_km_m)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.dt_s = float(dt_s)
        self.gains = gains or InnerLoopGains()
        self._weight = self.mass_kg * self.gravity_m_s2
        self._lat0 = math.radians(origin_lat_deg)
        self._lon0 = math.radians(origin_lon_deg)
        self._r = EARTH_RADIUS_M
        self._r_cos = EARTH_RADIUS_M * math.cos(self._lat0)

        pos = np.asarray(position_m, dtype=float)
        on_ground = pos[2] > -GEAR_HEIGHT_M
        hover_lbf = 0.0 if on_ground else self.mass_kg * self.gravity_m_s2 / 4.0 / LBF
        fdm = self._fdm = self._initial_conditions(inertia, pos, on_ground, yaw_rad, seed, hover_lbf)

        node = fdm.get_property_manager().get_node
        self._model_properties(node, rotor_positions_m, drag_N_s_m, wind_m_s, turbulence_w20_m_s, turbulence_model,
                               turbulence_severity)  # fmt: skip

        self._cache_nodes(node, fdm)

        self._p = self._params()
        s = self._s = np.zeros(NS)
        s[S_QSP] = 1.0
        s[S_FIRST] = 1.0
        if not on_ground:
            s[S_THR : S_THR + 4] = hover_lbf * LBF
        # airborne start: the rotors start at the first command's thrusts, and JSBSim's initial derivatives are
        # recomputed with them (run_ic before the first time step), so a hovering start has no transient
        self._warm = not on_ground
        self._cmd: VehicleCommand | None = None
        self._cmd_key: tuple[float, float, float, float] | None = None
        self._cable = (0.0, 0.0, 0.0)
        self._n_for_dt: tuple[float, int] = (self.dt_s, 1)
        if on_ground:  # let the feet settle (the start above is at the static compression already)
            self._measure()
            for _ in range(200):
                self._substep()
        self._measure()
        self._vel = tuple(g() * FT for g in self._get_vel)
        self._acc = (0.0, 0.0, 0.0)  # (v_end - v_start) / dt_s of the last step, world NED, gravity included

    def _initial_conditions(self, inertia, pos, on_ground: bool, yaw_rad: float, seed: int, hover_lbf: float):
        """The FDM loaded and initialised at ``pos`` (on its feet on the ground, or hovering with the rotors at
        ``hover_lbf``): its first derivatives (and its multistep integrators' history) see these."""
        fdm = _load_fdm(self.mass_kg, inertia, self.gravity_m_s2)
        fdm.set_dt(self.dt_s)
        # resting on the feet: the CoG at the leg height less the static compression m g / (4 k), k = 2500 m N/m
        h_m = GEAR_HEIGHT_M - self.gravity_m_s2 / (4 * _FOOT_SPRING_N_M) if on_ground else -float(pos[2])
        fdm["ic/lat-gc-rad"] = self._lat0 + pos[0] / self._r
        fdm["ic/long-gc-rad"] = self._lon0 + pos[1] / self._r_cos
        fdm["ic/h-sl-ft"] = h_m / FT
        fdm["ic/psi-true-rad"] = float(yaw_rad) % (2 * math.pi)
        for k in ("ic/phi-rad", "ic/theta-rad", "ic/vn-fps", "ic/ve-fps", "ic/vd-fps", "ic/p-rad_sec",
                  "ic/q-rad_sec", "ic/r-rad_sec"):  # fmt: skip
            fdm[k] = 0.0
        fdm["atmosphere/randomseed"] = int(seed)
        fdm["simulation/randomseed"] = int(seed)
        for i in range(4):  # JSBSim's first derivatives (and its multistep integrators' history) see these
            fdm[f"external_reactions/rotor{i}/magnitude"] = hover_lbf
        if not fdm.run_ic():
            raise RuntimeError("JSBSim run_ic failed")
        return fdm

    def _model_properties(self, node, rotor_positions_m, drag_N_s_m: float, wind_m_s, turbulence_w20_m_s: float,
                          turbulence_model: str, turbulence_severity: int) -> None:  # fmt: skip
        """The model parameters that live in properties: rotor positions, moment ratio, drag, wind, turbulence."""
        a = self.arm_length_m / math.sqrt(2.0)
        if rotor_positions_m is None:
            xy = np.stack([ROTOR_X * a, ROTOR_Y * a], axis=-1)
        else:
            xy = np.asarray(rotor_positions_m, dtype=float)
            if xy.shape != (4, 2) or not np.all(np.isfinite(xy)):
                raise ValueError("JsbsimVehicle: rotor_positions_m must be four body (x, y) pairs in metres")
        self.rotor_positions_m = xy.copy()
        for i in range(4):
            base = f"external_reactions/rotor{i}/"
            node(base + "location-x-in").set_double_value(-xy[i, 0] / 0.0254)  # structural x is aft
            node(base + "location-y-in").set_double_value(xy[i, 1] / 0.0254)
            node(base + "location-z-in").set_double_value(0.0)
        node("towline/rotor-km-ft").set_double_value(self.rotor_km_m / FT)
        node("towline/drag-lbf_per_fps").set_double_value(drag_N_s_m * FT / LBF)
        node("external_reactions/cable/magnitude").set_double_value(1.0 / LBF)  # x, y, z then take newtons
        self._wind = tuple(node(f"atmosphere/wind-{c}-fps") for c in ("north", "east", "down"))
        self.set_wind(wind_m_s)
        if turbulence_w20_m_s > 0:
            node("atmosphere/turb-type").set_double_value(3.0 if turbulence_model == "milspec" else 4.0)
            node("atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps").set_double_value(turbulence_w20_m_s / FT)
            node("atmosphere/turbulence/milspec/severity").set_double_value(float(int(turbulence_severity)))
        else:
            node("atmosphere/turb-type").set_double_value(0.0)

    def _cache_nodes(self, node, fdm) -> None:
        """The properties read and written every step, as bound setters and getters."""
        self._set_rotor = tuple(node(f"external_reactions/rotor{i}/magnitude").set_double_value for i in range(4))
        self._set_cable = tuple(node(f"external_reactions/cable/{c}").set_double_value for c in "xyz")
        self._get_att = tuple(node(f"attitude/{c}-rad").get_double_value for c in ("phi", "theta", "psi"))
        self._get_pqr = tuple(node(f"velocities/{c}-rad_sec").get_double_value for c in "pqr")
        self._get_vel = tuple(node(f"velocities/v-{c}-fps").get_double_value for c in ("north", "east", "down"))
        self._get_pos = (node("position/lat-gc-rad").get_double_value, node("position/long-gc-rad").get_double_value,
                         node("position/h-sl-ft").get_double_value)  # fmt: skip
        self._get_wow = tuple(node(f"contact/unit[{i}]/WOW").get_double_value for i in range(4))
        self._get_time = node("simulation/sim-time-sec").get_double_value
        self._run = fdm.run
        for set_c in self._set_cable:  # the model file's direction is only a placeholder
            set_c(0.0)

    # --- parameters ---

    def _params(self) -> Array:
        g, p = self.gains, np.zeros(NP)
        tmax = self.max_thrust_N / 4.0
        a = self.arm_length_m / math.sqrt(2.0)
        p[P_MASS], p[P_G], p[P_TMAX] = self.mass_kg, self.gravity_m_s2, tmax
        p[P_ALPHA] = 1.0 - math.exp(-self.dt_s / self.motor_time_constant_s)
        p[P_DT] = self.dt_s
        p[P_KATT : P_KATT + 3] = g.attitude_p
        p[P_YAWW] = min(max(g.yaw_weight, 0.0), 1.0)
        p[P_RMAX : P_RMAX + 3] = g.rate_max_rad_s
        kp = np.asarray(g.rate_p, dtype=float)
        ki = np.asarray(g.rate_i, dtype=float)
        kd = np.asarray(g.rate_d, dtype=float) if g.rate_d is not None else kp * self.motor_time_constant_s
        p[P_KP : P_KP + 3], p[P_KI : P_KI + 3], p[P_KD : P_KD + 3] = kp, ki, kd
        j = np.asarray(self.inertia_kgm2)
        p[P_J : P_J + 3] = j
        tau_max = np.array([4 * a * tmax / 2, 4 * a * tmax / 2, 4 * self.rotor_km_m * tmax / 2])
        with np.errstate(divide="ignore"):
            p[P_ILIM : P_ILIM + 3] = np.where(ki > 0, g.rate_int_limit * tau_max / j / np.maximum(ki, 1e-12), 0.0)
        p[P_A], p[P_KM], p[P_N2LBF] = a, self.rotor_km_m, 1.0 / LBF
        p[P_ITHR] = 0.3 * self.mass_kg * self.gravity_m_s2
        return p

    # --- stepping ---

    def _n(self, dt_s: float) -> int:
        last_dt, last_n = self._n_for_dt
        if dt_s == last_dt:
            return last_n
        n = round(dt_s / self.dt_s)
        if n < 1 or abs(n * self.dt_s - dt_s) > 1e-9 * max(dt_s, 1e-3):
            raise ValueError(f"dt_s={dt_s} is not a multiple of the JSBSim step {self.dt_s}")
        self._n_for_dt = (dt_s, n)
        return n

    def _measure(self) -> None:
        ga, gw = self._get_att, self._get_pqr
        self._meas = (ga[0](), ga[1](), ga[2](), gw[0](), gw[1](), gw[2]())

    def _substep(self) -> None:
        s = self._s
        if self._warm:
            s[S_WARM] = 1.0
        rate_control(self._p, s, *self._meas)
        sr = self._set_rotor
        sr[0](s[S_OUT])
        sr[1](s[S_OUT + 1])
        sr[2](s[S_OUT + 2])
        sr[3](s[S_OUT + 3])
        if self._warm:
            self._warm = False
            self._fdm.run_ic()  # still the initial state: only the derivatives change
            self.set_wind(self._wind_m_s)  # run_ic restored the initial condition's (zero) wind
        self._run()
        self._measure()

    def _advance(self, dt_s: float, external_force_N) -> None:
        n = self._n(dt_s)
        fx, fy, fz = float(external_force_N[0]), float(external_force_N[1]), float(external_force_N[2])
        if (fx, fy, fz) != self._cable:
            sc = self._set_cable
            sc[0](fx)
            sc[1](fy)
            sc[2](fz)
            self._cable = (fx, fy, fz)
        for _ in range(n):
            self._substep()
        gv = self._get_vel
        vn, ve, vd = gv[0]() * FT, gv[1]() * FT, gv[2]() * FT
        v0 = self._vel
        k = 1.0 / dt_s
        self._acc = ((vn - v0[0]) * k, (ve - v0[1]) * k, (vd - v0[2]) * k)
        self._vel = (vn, ve, vd)

    def _load_command(self, cmd: VehicleCommand) -> None:
        s = self._s
        self._cmd = cmd
        if not cmd.motors_on:
            s[S_MODE] = MODE_OFF
            self._cmd_key = None
            return
        if cmd.attitude_wxyz is None:  # a new object with the same force and heading: nothing to recompute
            f = cmd.force_N
            key = (float(f[0]), float(f[1]), float(f[2]), float(cmd.yaw_rad))
            if key == self._cmd_key:
                return
            self._cmd_key = key
        else:
            self._cmd_key = None
        if cmd.attitude_wxyz is not None:
            q = np.asarray(cmd.attitude_wxyz, dtype=float)
            q = q / np.linalg.norm(q)
            s[S_QSP : S_QSP + 4] = q
            if cmd.thrust_fraction is not None:
                s[S_TSP] = min(max(float(cmd.thrust_fraction), 0.0), 1.0) * self.max_thrust_N
            else:
                s[S_TSP] = min(float(np.linalg.norm(cmd.force_N)), self.max_thrust_N)
            s[S_MODE] = MODE_ATTITUDE
            return
        f = limit_force(cmd.force_N, self.max_thrust_N, self.max_tilt_rad)
        s[S_F : S_F + 3] = f
        s[S_YAW] = float(cmd.yaw_rad)
        s[S_MODE] = MODE_FORCE

    def step(self, dt_s: float, cmd: VehicleCommand, external_force_N) -> None:
        """Advance by ``dt_s`` (a multiple of ``self.dt_s``) under the autopilot command ``cmd`` and the external
        (cable) force ``external_force_N`` (world NED, N, at the CoG), both held over the step.  A command object
        is read when it is a new object (``VehicleCommand`` is frozen: do not mutate its arrays in place)."""
        if cmd is not self._cmd:
            self._load_command(cmd)
        self._advance(dt_s, external_force_N)

    def step_rotors(self, dt_s: float, controls, external_force_N) -> None:
        """Advance with PX4's normalised motor outputs (``HIL_ACTUATOR_CONTROLS.controls[0:4]``, 0..1, PX4 quad-x
        order: see the rotor table) instead of our inner loops: rotor i's thrust command is
        ``controls[i] * max_thrust_N / 4`` (then the motor lag)."""
        s = self._s
        self._cmd = self._cmd_key = None
        tmax = self.max_thrust_N / 4.0
        for i in range(4):
            s[S_ROT + i] = min(max(float(controls[i]), 0.0), 1.0) * tmax
        s[S_MODE] = MODE_ROTORS
        self._advance(dt_s, external_force_N)

    def step_body_rates(self, dt_s: float, rates_rad_s, thrust_fraction: float, external_force_N) -> None:
        """Advance with a body-rate setpoint (rad/s, FRD) and collective thrust (0..1 of max), as
        SET_ATTITUDE_TARGET with body rates: the rate loop, mixer and motors only."""
        s = self._s
        self._cmd = self._cmd_key = None
        s[S_RCMD : S_RCMD + 3] = np.asarray(rates_rad_s, dtype=float)
        s[S_TSP] = min(max(float(thrust_fraction), 0.0), 1.0) * self.max_thrust_N
        s[S_MODE] = MODE_RATES
        self._advance(dt_s, external_force_N)

    # --- outputs ---

    def state(self) -> VehicleState:
        """Position (CoG), velocity, acceleration (``(v_end - v_start) / dt_s`` over the last step, gravity
        included, as ``PointVehicle``) in world NED; attitude body FRD -> NED (scalar part >= 0); body rates;
        ``landed``: a foot on the ground, rotor thrust below the weight and |v_z| < 0.2 m/s."""
        gp = self._get_pos
        pos = np.array(((gp[0]() - self._lat0) * self._r, (gp[1]() - self._lon0) * self._r_cos, -gp[2]() * FT))
        m = self._meas
        qw, qx, qy, qz = quat_from_euler(m[0], m[1], m[2])
        quat = np.array((qw, qx, qy, qz) if qw >= 0.0 else (-qw, -qx, -qy, -qz))  # JSBSim's psi is in [0, 2 pi)
        s = self._s
        landed = False
        if abs(self._vel[2]) < 0.2 and s[S_THR] + s[S_THR + 1] + s[S_THR + 2] + s[S_THR + 3] < self._weight:
            gw = self._get_wow
            landed = gw[0]() + gw[1]() + gw[2]() + gw[3]() > 0.5
        return VehicleState(pos, np.array(self._vel), quat, np.array(m[3:6]), np.array(self._acc), landed)

    def set_wind(self, wind_m_s) -> None:
        """Steady wind, NED m/s (the velocity of the air)."""
        self._wind_m_s = tuple(float(w) for w in np.asarray(wind_m_s, dtype=float))
        for node_w, w in zip(self._wind, self._wind_m_s, strict=True):
            node_w.set_double_value(w / FT)

    @property
    def time_s(self) -> float:
        """JSBSim's simulation time (s), including the ground-settling steps at construction."""
        return self._get_time()

    @property
    def rotor_thrusts_N(self) -> Array:
        """Actual rotor thrusts (after the motor lag), PX4 quad-x order."""
        return self._s[S_THR : S_THR + 4].copy()

    @property
    def attitude_setpoint_wxyz(self) -> Array:
        return self._s[S_QD : S_QD + 4].copy()

    @property
    def rate_setpoint_rad_s(self) -> Array:
        return self._s[S_RSP : S_RSP + 3].copy()

    @property
    def torque_setpoint_Nm(self) -> Array:
        return self._s[S_TAU : S_TAU + 3].copy()

    @property
    def fdm(self) -> jsbsim.FGFDMExec:
        """The JSBSim executive (for inspection: e.g. ``fdm.get_propagate().get_Tl2b()``)."""
        return self._fdm
