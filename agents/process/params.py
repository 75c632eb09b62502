"""The preflight's parameter check (issue 16): before arming, the agent reads the PX4 parameters the mission's
laws and failsafes depend on (``towline agent`` passes ``mission.px4_sitl.law_params``, what any vehicle, a real
one with an RC receiver too, must hold; with ``--params-profile sitl`` also the SITL rig's settings, all that
``towline run`` writes into every PX4 SITL instance, ``mission_params``) and refuses to fly with one line naming
each wrong one, or, with ``--params set``, sets them and reads them back.  ``--params off`` skips it (the
embedded autopilot, whose behaviour is the mission's by construction and which carries only a few of PX4's
parameters).

The why of each parameter lives beside its value in ``mission.px4_sitl.mission_params``: the hover-thrust
estimator off (it would learn the cable load), PX4's acceleration decoupling off (the contract a = F/m + g e3),
the tilt and thrust limits, the offboard-loss time and action, PX4's own disarms off."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from agents.process.vehicle import VehicleLink

log = logging.getLogger(__name__)

PARAM_INT32 = 6  # MAV_PARAM_TYPE_INT32
PARAM_MODES = ("check", "set", "off")
# a REAL32 parameter travels as a float32: ~7 significant digits survive the round trip
REAL32_REL_TOL, REAL32_ABS_TOL = 1e-5, 1e-6


@dataclass(frozen=True)
class ParamCheck:
    name: str
    needs: float
    value: float | None  # None: the vehicle has no such parameter (or did not answer)
    is_int: bool

    @property
    def ok(self) -> bool:
        if self.value is None:
            return False
        if self.is_int:
            return int(self.value) == int(self.needs)
        return math.isclose(self.value, self.needs, rel_tol=REAL32_REL_TOL, abs_tol=REAL32_ABS_TOL)

    def problem(self) -> str:
        """What is wrong with it, in a few words (``ok`` parameters have nothing to say)."""
        if self.value is None:
            return f"{self.name} not on the vehicle (needs {_fmt(self.needs, self.is_int)})"
        return f"{self.name} is {_fmt(self.value, self.is_int)} (needs {_fmt(self.needs, self.is_int)})"

    def as_json(self) -> dict:
        return {"value": self.value, "needs": self.needs, "ok": self.ok}


def _fmt(v: float, is_int: bool) -> str:
    return str(int(v)) if is_int else f"{v:.6g}"


def refusal(checks: list[ParamCheck]) -> str | None:
    """The one line that names every wrong parameter, or None when all are right."""
    wrong = [c.problem() for c in checks if not c.ok]
    return f"PX4 parameters: {'; '.join(wrong)}" if wrong else None


async def read_params(vehicle: VehicleLink, required: dict[str, tuple[float, int]]) -> list[ParamCheck] | None:
    """Each of ``required`` (name -> (value, MAV_PARAM_TYPE)) as the vehicle holds it, in order; None if the
    vehicle sent no parameter list."""
    have = await vehicle.get_params()
    if have is None:
        return None
    return [ParamCheck(n, float(v), have.get(n), t == PARAM_INT32) for n, (v, t) in required.items()]


async def check_params(
    vehicle: VehicleLink, required: dict[str, tuple[float, int]], mode: str
) -> tuple[dict, str | None]:
    """The preflight's parameter step in ``mode`` (``PARAM_MODES``): what it checked (``stats.preflight``'s
    ``params``: per name the value read, the value needed, whether it is right, and what was set) and the
    refusal's line, or None."""
    if mode == "off" or not required:
        return {"mode": mode, "checked": {}}, None
    checks = await read_params(vehicle, required)
    if checks is None:
        return {"mode": mode, "checked": {}}, "PX4 parameters: the vehicle sent no parameter list"
    report: dict = {"mode": mode, "set": []}
    if mode == "set":
        for c in checks:
            if not c.ok and c.value is not None:
                if await vehicle.set_param(c.name, c.needs, c.is_int):
                    report["set"].append(c.name)
        if report["set"]:
            checks = await read_params(vehicle, required) or checks  # read back: what the vehicle now holds
    report["checked"] = {c.name: c.as_json() for c in checks}
    for c in checks:
        log.info("uav %d: preflight: %s", vehicle.uav, f"{c.name} ok" if c.ok else c.problem())
    return report, refusal(checks)
