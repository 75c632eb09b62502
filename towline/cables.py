"""Cable geometry and statics shared by the simulator (initial hover) and the laws.

Cable i (5-1): ``r_i = r_o + R_o p_i + l_i eta_i``, ``eta_i`` from the attachment point
to the UAV; tension ``lambda_i >= 0`` pulls the payload along ``+eta_i``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from towline.payload import E3, PayloadModel, generalized_inverse

Array = NDArray[np.float64]


def mu_for_cable_angle(
    payload_mass_kg: float, gravity_m_s2: float, attach_m: Array, angle_deg: float, lean: str
) -> float:
    """The radial gain of 5-5 that tilts the hover cables by ``angle_deg`` from the vertical.

    In hover each point carries about ``m_o g / n`` vertically, the radial term adds
    ``|mu| |p^c|`` horizontally, so ``tan(angle) = |mu| |p^c| n / (m_o g)``.  The thesis'
    ``mu = -m_o g / n`` (5-4) gives 58 deg with |p^c| = 1.59 m, not the 45 deg it states
    (erratum, DESIGN.md); the angle is therefore the setting, mu derived from it.
    ``lean = "inward"`` (mu < 0, the thesis' sign) pulls the payload's points toward the
    centre, so the UAVs sit inside the rim; ``"outward"`` (mu > 0) spreads them."""
    n = attach_m.shape[0]
    rad = float(np.mean(np.linalg.norm(attach_m - attach_m.mean(axis=0), axis=-1)))
    mag = payload_mass_kg * gravity_m_s2 / n * np.tan(np.radians(angle_deg)) / rad
    return -mag if lean == "inward" else mag


def hover_attachment_forces(model: PayloadModel, mu: float) -> Array:
    """The attachment forces that hold the payload level and still (R_o = I): the radial
    term (5-5) plus the gravity wrench distributed by the generalized inverse (2-25),
    exactly what the agents' laws ask for at the agreed equilibrium; (n, 3) world, N."""
    p = model.attachment_m
    w = np.concatenate([np.zeros(3), -model.mass_kg * model.gravity_m_s2 * E3])
    Jdag = generalized_inverse(np.eye(3), p)
    return mu * (p - p.mean(axis=0)) + np.einsum("nij,j->ni", Jdag, w)
