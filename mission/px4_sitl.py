"""PX4 SITL instances for ``towline run --autopilot px4``: the build check, the instances, their parameters.

A run with PX4 (docs/px4-sitl.md) starts the simulation server as PX4's simulator (``towline sim --autopilot
px4``: TCP 4560+i), then one PX4 per vehicle::

    PX4_SIM_MODEL=none_iris  PATH=<out>/px4/rc:$PATH  <build>/bin/px4 -d -i <i> -w <out>/px4/<i> <build>/etc

``-i i`` makes it sysid i+1 on the offboard port 14540+i (PX4's ``px4-rc.mavlink``; instances above 9 all send
to 14549 there).  Parameters cannot move those ports, the start-up script does: PX4's ``rcS`` sources
``px4-rc.mavlink`` through ``PATH`` ("user defined mavlink streams for instances can be in PATH"), so the
wrapper in ``<out>/px4/rc`` runs PX4's own script and, for instances above 9, starts one more onboard link
to Towline's 14700+i (DESIGN.md; the agents' ``vehicle_port``).  Once the server's clock runs (every PX4
connected), ``set_parameters`` writes what the towing mission needs over MAVLink (PARAM_SET, confirmed by
the PARAM_VALUE echo, PX4's bytewise encoding of integers) on the vehicle's offboard port, before the agent
binds it.
"""

from __future__ import annotations

import logging
import math
import os
import re
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from towline.scenario import Scenario, ScenarioError
from towline.wiring import VEHICLE_PORT_HIGH_BASE, VEHICLE_PORT_LOW_MAX

log = logging.getLogger(__name__)

SUPPORTED_VERSION = (1, 16)
SIM_MODEL = "none_iris"  # airframe 10016: an external simulator on TCP 4560+i, PX4's quad-x
HIGH_INSTANCE_LOCAL_BASE = 14880  # local UDP port of the extra offboard link of instances above 9 (14890+)
INT32, REAL32 = mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32

RC_MAVLINK = """#!/bin/sh
# Towline: sourced by PX4's rcS through PATH instead of etc/init.d-posix/px4-rc.mavlink.
# PX4's own links first; PX4 sends the offboard link of every instance above 9 to 14549, which
# separate agent processes cannot share, so those instances get one more onboard link to 14700+i.
. "${{R}}etc/init.d-posix/px4-rc.mavlink"
if [ "$px4_instance" -gt {low_max} ]; then
\tmavlink start -x -u $(({local_base}+px4_instance)) -r 4000000 -f -m onboard -o $(({remote_base}+px4_instance))
fi
"""


class Px4SetupError(RuntimeError):
    """A PX4 instance did not come up or refused a parameter (one line, for the CLI)."""


@dataclass(frozen=True)
class Px4Build:
    root: Path
    binary: Path
    etc: Path
    version: str | None  # e.g. "v1.16.0", None when the build does not say


def check_build(build_dir: str | os.PathLike | None, any_version: bool = False) -> Px4Build:
    """The PX4 SITL build at ``build_dir`` (e.g. ``PX4-Autopilot/build/px4_sitl_default``), or a ScenarioError
    naming what is missing: no directory, no ``bin/px4``, no ``none_iris`` airframe, or a version other
    than v1.16 (``any_version`` accepts it with a warning)."""
    if build_dir is None:
        raise ScenarioError("--px4", "PX4_BUILD_DIR", "required with --autopilot px4 (or TOWLINE_PX4_BUILD): a PX4 "
                            "SITL build directory such as PX4-Autopilot/build/px4_sitl_default "
                            "(make px4_sitl_default)")  # fmt: skip
    root = Path(build_dir).expanduser().resolve()
    if not root.is_dir():
        raise ScenarioError("--px4", str(root), "no such directory (expected a PX4 SITL build directory)")
    binary = root / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise ScenarioError("--px4", str(root), "no executable bin/px4: not a PX4 SITL build (make px4_sitl_default)")
    etc = root / "etc"
    airframes = etc / "init.d-posix" / "airframes"
    if not (etc / "init.d-posix" / "rcS").is_file() or not any(airframes.glob(f"*_{SIM_MODEL}")):
        raise ScenarioError("--px4", str(root), f"no etc/init.d-posix with the {SIM_MODEL} airframe: not a SITL build")
    version = build_version(root)
    want = "v{}.{}".format(*SUPPORTED_VERSION)
    if version is None:
        log.warning("PX4 build %s does not say its version (no src/lib/version/build_git_version.h); "
                    "Towline is checked against %s", root, want)  # fmt: skip
    else:
        m = re.match(r"v?(\d+)\.(\d+)", version)
        if m is None or (int(m[1]), int(m[2])) != SUPPORTED_VERSION:
            if not any_version:
                raise ScenarioError("--px4", str(root), f"PX4 {version}: Towline's PX4 mode needs {want}.x "
                                    "(--px4-any-version tries it anyway)")  # fmt: skip
            log.warning("PX4 %s is not %s.x: trying anyway (--px4-any-version)", version, want)
    return Px4Build(root, binary, etc, version)


def build_version(root: Path) -> str | None:
    """PX4_GIT_TAG_STR of the build's generated version header."""
    header = root / "src" / "lib" / "version" / "build_git_version.h"
    try:
        m = re.search(r'#define\s+PX4_GIT_TAG_STR\s+"([^"]+)"', header.read_text(errors="replace"))
    except OSError:
        return None
    return m[1] if m else None


def prepare_instances(
    out: Path, count: int, remote_high_base: int = VEHICLE_PORT_HIGH_BASE, build: Px4Build | None = None
) -> Path:
    """Instance work directories ``out/px4/<i>``, the module links of ``build`` (:func:`link_modules`) and the rc
    directory to put first on PX4's PATH."""
    if build is not None:
        link_modules(build, out)
    rc = out / "px4" / "rc"
    rc.mkdir(parents=True, exist_ok=True)
    script = rc / "px4-rc.mavlink"
    script.write_text(
        RC_MAVLINK.format(
            local_base=HIGH_INSTANCE_LOCAL_BASE, remote_base=remote_high_base, low_max=VEHICLE_PORT_LOW_MAX
        )
    )  # the port rule: towline.wiring
    script.chmod(0o755)
    for i in range(count):
        (out / "px4" / str(i)).mkdir(parents=True, exist_ok=True)
    return rc


def link_dir(out: Path) -> Path:
    """Where a run's own links to the PX4 binary live (``out/px4/bin``)."""
    return out / "px4" / "bin"


def module_names(build: Px4Build) -> list[str]:
    """The ``px4-<module>`` commands PX4's start-up scripts call: the build's ``links.txt`` where it has one (the
    shared runtime's), else the ``px4-*`` entries of its ``bin/`` (a build tree's symbolic links)."""
    listing = build.root / "links.txt"
    if listing.is_file():
        names = [ln.strip() for ln in listing.read_text(errors="replace").splitlines()]
    else:
        names = [p.name for p in (build.root / "bin").iterdir()]
    return sorted(n for n in names if n.startswith("px4-") and "/" not in n and not n.endswith(".sh"))


def link_modules(build: Px4Build, out: Path) -> Path:
    """``out/px4/bin``: ``px4`` linked to the build's binary, every module command linked to that ``px4``, and the
    build's ``px4-alias.sh``.  PX4 puts the directory of the binary it was started as first on the start-up
    script's PATH and each ``px4-<module>`` client is the binary under another name (platforms/posix main.cpp),
    so the build's own ``bin/px4-*`` links are only needed if PX4 is started from there.  A copy that lost them
    (archive tools, read-only shared folders: they arrive as small regular files without the execute bit, and
    the start-up script then fails on every ``param`` with "Permission denied") runs as it is, unmodified."""
    d = link_dir(out)
    d.mkdir(parents=True, exist_ok=True)

    def link(name: str, target: str | Path) -> None:
        p = d / name
        if p.is_symlink() or p.exists():
            p.unlink()
        p.symlink_to(target)

    link("px4", build.binary)
    for name in module_names(build):
        link(name, "px4")
    alias = build.root / "bin" / "px4-alias.sh"
    if alias.is_file():
        link("px4-alias.sh", alias)
    return d


def instance_command(build: Px4Build, out: Path, i: int) -> list[str]:
    """PX4 instance ``i``, started through the run's own links (:func:`link_modules`) with a /tmp of its own
    (``mission.px4_private_tmp``: PX4's lock and socket paths there are fixed per instance index)."""
    px4 = [str(link_dir(out) / "px4"), "-d", "-i", str(i), "-w", str(out / "px4" / str(i)), str(build.etc)]
    keep = [str(out.resolve()), str(build.root), str(Path(build.binary).resolve().parent)]
    return [sys.executable, "-m", "mission.px4_private_tmp", *(a for k in keep for a in ("--keep", k)), "--", *px4]


def instance_env(rc_dir: Path, base: dict | None = None, sim_host: str | None = None) -> dict:
    """PX4's environment: the airframe, the run's rc directory first on PATH, and where its simulator is
    (px4-rc.mavlinksim: ``sim_host`` as PX4_SIM_HOST_ADDR, ``simulator_mavlink start -t ADDR``; None: this
    machine's 127.0.0.1, whatever the caller's environment says)."""
    env = dict(os.environ if base is None else base)
    env["PX4_SIM_MODEL"] = SIM_MODEL
    env["PATH"] = f"{rc_dir}{os.pathsep}{env.get('PATH', '')}"
    env.pop("PX4_SIM_HOSTNAME", None)
    env.pop("PX4_SIM_HOST_ADDR", None)
    if sim_host is not None:
        env["PX4_SIM_HOST_ADDR"] = sim_host
    return env


# The SITL rig's settings among ``mission_params`` (besides the inner-loop gains, ``inner_loop_params``): what the
# simulated vehicle needs because it has no RC, no ground station and a simulated RTK GNSS -- not what the laws
# depend on.  A field vehicle has an RC receiver (COM_RC_IN_MODE 0..3, the pilot in charge), its own RC-loss and
# GCS-loss failsafes, its own EKF2 tuning for its GNSS, and its own attitude and rate tuning for its airframe.
SITL_RIG_PARAMS = ("COM_RC_IN_MODE", "COM_RCL_EXCEPT", "NAV_DLL_ACT", "EKF2_GPS_P_NOISE", "EKF2_HGT_REF")


def law_params(sc: Scenario) -> dict[str, tuple[float, int]]:
    """What the laws and the mission's failsafes depend on: what every vehicle, a real one too, must hold before
    the agent arms it (``towline agent --params check``, the default profile ``field``).  The same values as in
    ``mission_params``, in its order, without the SITL rig's (``sitl_rig_params``)."""
    rig = sitl_rig_params(sc)
    return {n: v for n, v in mission_params(sc).items() if n not in rig}


def sitl_rig_params(sc: Scenario) -> dict[str, tuple[float, int]]:
    """The SITL rig's settings that ``towline run`` writes beside the law set (``SITL_RIG_PARAMS``: no RC, no GCS,
    the simulated RTK GNSS; the inner-loop gains of the simulated airframe): checked by an agent only with
    ``--params-profile sitl``."""
    every = mission_params(sc)
    return {n: every[n] for n in (*SITL_RIG_PARAMS, *inner_loop_params(sc))}


def mission_params(sc: Scenario) -> dict[str, tuple[float, int]]:
    """Everything a towing run writes into every PX4 SITL instance: the law set (``law_params``) and the SITL rig's
    (``sitl_rig_params``), in one order (names, values, ranges as in PX4 v1.16's parameter files)."""
    from sim_bridge.autopilot import MISSION_OFFBOARD_LOSS_S, thrust_min_fraction

    v = sc.vehicles
    hover = v.mass_kg * sc.payload.gravity_m_s2 / v.max_thrust_N
    return {
        # the hover-thrust estimator would learn the cable load and the force PX4 applies would no longer be the
        # force the agent asked for: off, with the vehicle's own hover output (thrust linear in the output,
        # THR_MDL_FAC 0, as the simulated rotors are)
        "MPC_USE_HTE": (0, INT32),
        # the agents' contract is a = F/m + g e3 (DESIGN.md): PX4's default (1) tilts for the horizontal acceleration
        # as if the vertical one were 0, which scales the horizontal force by (g - a_z)/g -- x1.6 for a vehicle
        # carrying ~0.7 of its weight on its cable (ULog of instance 0, lift hover: thrust x 0.31 for 0.19 asked)
        "MPC_ACC_DECOUPLE": (0, INT32),
        "MPC_THR_HOVER": (min(max(hover, 0.1), 0.8), REAL32),
        "MPC_TILTMAX_AIR": (float(v.max_tilt_deg), REAL32),
        "MPC_THR_MAX": (1.0, REAL32),
        "MPC_THR_MIN": (thrust_min_fraction(v.mass_kg, v.max_thrust_N, sc.payload.gravity_m_s2), REAL32),  # landing
        # PX4's land detector (MulticopterLandDetector::_get_maybe_landed_state) judges "no thrust" against
        # MPC_MANTHR_MIN + 0.01 whenever climb-rate control is off -- as in offboard acceleration control, the
        # agents' mode -- while the position controller never outputs less than MPC_THR_MIN: with the defaults
        # (0.08 against 0.12) a vehicle standing on the ground at idle is never "landed" (ULog, finish = land:
        # ground_contact 1, maybe_landed 0 for 10 s).  MANTHR_MIN only bounds the stabilized mode's stick.
        "MPC_MANTHR_MIN": (thrust_min_fraction(v.mass_kg, v.max_thrust_N, sc.payload.gravity_m_s2), REAL32),
        # offboard: setpoints stop -> Hold, as the embedded autopilot does (why 0.3 s and not PX4's 1 s: there)
        "COM_OF_LOSS_T": (MISSION_OFFBOARD_LOSS_S, REAL32),
        "COM_OBL_RC_ACT": (5, INT32),
        # SITL has no RC and no GCS (the rig's: SITL_RIG_PARAMS)
        "COM_RC_IN_MODE": (4, INT32),
        "COM_RCL_EXCEPT": (4, INT32),  # bit 2: offboard ignores manual-control loss
        "NAV_DLL_ACT": (0, INT32),
        # the agents arm and take off on their own schedule and decide themselves when to disarm (agents.process
        # .ground, .landing): PX4's own disarms (before takeoff: 10 s by default; after landing: 2 s) are off
        "COM_DISARM_PRFLT": (-1.0, REAL32),
        "COM_DISARM_LAND": (-1.0, REAL32),  # a vehicle on slack cables beside the payload is not "landed for good"
        # the simulated GNSS is RTK grade (sim_bridge.px4_hil.HilNoise): let EKF2 trust it accordingly
        "EKF2_GPS_P_NOISE": (0.1, REAL32),
        # height from the GNSS, not the barometer: the simulated baro's noise and drift put EKF2's height 3-6 cm
        # off the truth (ULog, lift hover), more than the mission's 5 cm budget; the RTK-grade GNSS is better
        "EKF2_HGT_REF": (1, INT32),
        **inner_loop_params(sc),
    }


def torque_authority_rad_s2(rotor_xy_m, rotor_km_m: float, rotor_max_thrust_N: float, inertia_kgm2) -> np.ndarray:
    """Angular acceleration (rad/s^2, body FRD roll, pitch, yaw) that a unit normalised torque setpoint of PX4's
    rate controller produces on the simulated vehicle: PX4's control allocation (ControlAllocationPseudoInverse,
    multirotor: the pseudo-inverse of the rotors' effectiveness, roll and pitch columns scaled to
    ``sqrt(|col|^2 / (n / 2))``, yaw to its largest entry) applied to rotors of ``rotor_max_thrust_N`` each at
    ``rotor_xy_m`` (FRD, the airframe's CA_ROTOR<i>_PX/PY) with moment ratio +-``rotor_km_m`` (CCW rotors 0 and
    1 positive).  The allocation's own CA_ROTOR_CT cancels out of the normalised columns."""
    xy = np.asarray(rotor_xy_m, dtype=float)
    km = np.array([rotor_km_m, rotor_km_m, -rotor_km_m, -rotor_km_m])
    eff = np.vstack([-xy[:, 1], xy[:, 0], km, -np.ones(len(xy))])  # roll, pitch, yaw torque and thrust per unit thrust
    mix = np.linalg.pinv(eff)
    n = len(xy)
    rp = max(math.sqrt(float(mix[:, 0] @ mix[:, 0]) / (n / 2)), math.sqrt(float(mix[:, 1] @ mix[:, 1]) / (n / 2)))
    cols = np.column_stack([mix[:, 0] / rp, mix[:, 1] / rp, mix[:, 2] / float(mix[:, 2].max())])
    torque = (eff[:3] * rotor_max_thrust_N) @ cols  # (3, 3): torque about each axis per unit setpoint of each
    return np.diag(torque) / np.asarray(inertia_kgm2, dtype=float)


def inner_loop_params(sc: Scenario) -> dict[str, tuple[float, int]]:
    """PX4's attitude and rate gains that give the scenario's vehicle the inner loops of the embedded autopilot
    (``sim_bridge.physics.inner_loops.InnerLoopGains``: attitude P 14 / 14 / 2.8 rad/s per rad, rate loop
    60 / 60 / 20 rad/s with the D zero on the motor pole).  PX4's defaults are tuned for the iris (1.5 kg, half
    this vehicle's inertia): on this vehicle they give a rate loop of ~7.5 rad/s (0.15 x 52 rad/s^2 per unit
    torque), an attitude response lagging its setpoint by 150-250 ms (ULog), and the cable law's 5 rad/s
    direction loop on top of it diverges within 1-2 s of the mission start.  PX4's rate controller is
    ``K (P e + I int e - D de/dt)`` in normalised torque (mc_rate_control), so ``K P = rate_p / authority``;
    MC_*RATE_K carries the factor PX4's MC_*RATE_P range (<= 0.5 to 0.6) cannot."""
    from sim_bridge.physics.inner_loops import InnerLoopGains
    from sim_bridge.px4_hil import PX4_IRIS_ROTOR_KM_M, PX4_IRIS_ROTOR_XY_M

    v, g = sc.vehicles, InnerLoopGains()
    auth = torque_authority_rad_s2(PX4_IRIS_ROTOR_XY_M, PX4_IRIS_ROTOR_KM_M, v.max_thrust_N / 4, v.inertia_kgm2)
    tau_m = 0.02  # the motor time constant of the simulated rotors (sim_bridge.px4_hil): the D zero cancels it
    out: dict[str, tuple[float, int]] = {}
    for axis, name in enumerate(("ROLL", "PITCH", "YAW")):
        kp = g.rate_p[axis] / auth[axis]  # normalised torque per rad/s of rate error
        k = min(5.0, max(1.0, kp / 0.3))  # keep P in PX4's usual range, the rest in K
        out[f"MC_{name}RATE_K"] = (k, REAL32)
        out[f"MC_{name}RATE_P"] = (kp / k, REAL32)
        out[f"MC_{name}RATE_D"] = (tau_m * kp / k if axis < 2 else 0.0, REAL32)
        out[f"MC_{name}RATE_I"] = ((1.33 if axis < 2 else 0.5) * kp / k, REAL32)  # PX4's default I/P ratios
        out[f"MC_{name}_P"] = (g.attitude_p[axis], REAL32)
    return out


def _wire(value: float, ptype: int) -> float:
    """PX4 encodes parameters bytewise: an INT32 travels as the float with the same four bytes."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _unwire(value: float, ptype: int) -> float:
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def set_parameters(
    port: int,
    sysid: int,
    params: dict[str, tuple[float, int]],
    *,
    host: str = "127.0.0.1",
    heartbeat_timeout_s: float = 120.0,
    tries: int = 5,
    reply_timeout_s: float = 1.0,
) -> dict[str, float]:
    """Listen on ``host:port`` (the vehicle's offboard port, PX4 sends there), wait for ``sysid``'s HEARTBEAT,
    then PARAM_SET each parameter until PX4 echoes it in PARAM_VALUE with the value asked for.  Returns the
    confirmed values; raises Px4SetupError naming the instance and parameter otherwise."""
    conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=255, source_component=190,
                                      dialect="common")  # fmt: skip
    try:
        deadline = time.monotonic() + heartbeat_timeout_s
        while True:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=max(0.1, deadline - time.monotonic()))
            if hb is not None and hb.get_srcSystem() == sysid and hb.get_srcComponent() == 1:
                break
            if time.monotonic() > deadline:
                raise Px4SetupError(f"PX4 sysid {sysid}: no HEARTBEAT on UDP {port} within {heartbeat_timeout_s:g} s")
        done: dict[str, float] = {}
        for name, (value, ptype) in params.items():
            done[name] = _set_one(conn, sysid, name, value, ptype, tries, reply_timeout_s)
        return done
    finally:
        conn.close()


def _set_one(conn, sysid: int, name: str, value: float, ptype: int, tries: int, reply_timeout_s: float) -> float:
    got = None
    for _ in range(tries):
        conn.mav.param_set_send(sysid, 1, name.encode(), _wire(value, ptype), ptype)
        deadline = time.monotonic() + reply_timeout_s
        while time.monotonic() < deadline:
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if m is None or m.get_srcSystem() != sysid:
                continue
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
            if pid.rstrip("\x00") != name:
                continue
            got = _unwire(m.param_value, m.param_type)
            if math.isclose(got, float(value), rel_tol=1e-6, abs_tol=1e-6):
                return got
            break  # echoed, but another value: PX4 clamped or refused it; ask again, then give up
    if got is None:
        raise Px4SetupError(f"PX4 sysid {sysid}: no PARAM_VALUE for {name} after {tries} tries")
    raise Px4SetupError(f"PX4 sysid {sysid}: {name} stays {got:g}, asked for {value:g} (out of PX4's range?)")
