"""The chapter 6 winch leader's body and the geometry of its three winch cables (6-1), shared by the leader's
law (``agents.laws.winch``) and the physics (``sim_bridge.physics.towing``), which must see the same cables.

Winch cable j: ``rho_j = (r_l + R_l p^l_j) - (r_o + R_o p^o_j)`` from the payload point ``p^o_j`` (payload body,
from its CoG) to the leader point ``p^l_j`` (leader body, from its CoG); ``R`` body FRD -> world NED, ``r`` m world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towline.arrays import check_inertia, frozen_array
from towline.payload import rim_points

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LeaderBodySpec:
    """The chapter 6 leader: a rigid body tied to the payload by three winch cables.

    ``mass_kg`` kg; ``inertia_kgm2`` (3, 3) about the leader CoG, leader body axes; ``attach_leader_m`` (3, 3) rows:
    the cable points on the leader (leader body frame, from its CoG); ``attach_payload_m`` (3, 3) rows: the other ends
    on the payload (payload body frame, from the payload CoG).  Row j of both is winch cable j.
    """

    mass_kg: float
    inertia_kgm2: Array
    attach_leader_m: Array
    attach_payload_m: Array

    def __post_init__(self) -> None:
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ValueError(f"leader mass_kg must be positive, got {self.mass_kg}")
        object.__setattr__(self, "mass_kg", float(self.mass_kg))
        object.__setattr__(self, "inertia_kgm2", frozen_array(self.inertia_kgm2, (3, 3), "leader inertia_kgm2"))
        check_inertia(self.inertia_kgm2, "leader inertia_kgm2")
        object.__setattr__(self, "attach_leader_m", frozen_array(self.attach_leader_m, (3, 3), "attach_leader_m"))
        object.__setattr__(self, "attach_payload_m", frozen_array(self.attach_payload_m, (3, 3), "attach_payload_m"))


def leader_body_from_scenario(sc) -> LeaderBodySpec:
    """The chapter 6 leader body of a scenario's ``winch_leader`` section (a ``towline.scenario.Scenario``):
    its cable points on rings of ``attach_leader_radius_m`` (leader) and ``attach_payload_radius_m`` (payload,
    offset by the CoG offset b) at 0, 120 and 240 deg."""
    w, p = sc.winch_leader, sc.payload
    return LeaderBodySpec(
        mass_kg=w.mass_kg,
        inertia_kgm2=np.diag(w.inertia_kgm2),
        attach_leader_m=rim_points(3, w.attach_leader_radius_m, np.zeros(3)),
        attach_payload_m=rim_points(3, w.attach_payload_radius_m, np.array(p.cog_offset_m)),
    )


def winch_geometry(
    leader: LeaderBodySpec,
    R_o: Array,
    r_o: Array,
    omega_o: Array,
    v_o: Array,
    R_l: Array,
    r_l: Array,
    omega_l: Array,
    v_l: Array,
) -> tuple[Array, Array, Array]:
    """The three winch cables' geometry (6-1) between a payload and the leader body: ``R`` (3, 3) body FRD ->
    world NED, ``r`` m world, ``omega`` rad/s body, ``v`` m/s world, for the payload (``_o``) and the leader
    (``_l``).  Returns the unit directions ``rho_bar_j`` (3, 3) world, payload point -> leader point (the force
    on the payload per newton of tension), the lengths ``|rho_j|`` (3,) m and their rates d|rho_j|/dt (3,) m/s.
    The one place outside the physics' coupled kernel that computes them: the SITL server's cables
    (``sim_bridge.physics.towing.winch_cables``) and the leader's law (``agents.laws.winch``, 6-14) both call it."""
    po_w, pl_w = leader.attach_payload_m @ np.asarray(R_o).T, leader.attach_leader_m @ np.asarray(R_l).T
    rho = (np.asarray(r_l) + pl_w) - (np.asarray(r_o) + po_w)
    length = np.linalg.norm(rho, axis=-1)
    rho_bar = rho / np.maximum(length, 1e-12)[:, None]
    rho_dot = (np.asarray(v_l) + np.cross(np.asarray(R_l) @ np.asarray(omega_l), pl_w)) - (
        np.asarray(v_o) + np.cross(np.asarray(R_o) @ np.asarray(omega_o), po_w)
    )
    return rho_bar, length, np.sum(rho_dot * rho_bar, axis=-1)
