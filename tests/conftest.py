"""Shared helpers: the total wrench every agent applies, as the study runner applies it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from agents.laws.consensus import leader_inputs
from agents.laws.wrench import attachment_forces
from towline.payload import accel_full, adjoint_transpose

# Property tests draw the same examples on every run (CI must not pass or fail by luck);
# run with --hypothesis-profile=explore to search new ones.
settings.register_profile("towline", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None)
settings.load_profile("towline")


def total_wrench(laws, model, meas, ref, follower_state) -> np.ndarray:
    """Sum at the CoG of the leader's wrench and the followers' wrenches or forces (6,)."""
    l_in, _ = leader_inputs(laws.family, meas, ref)
    w = laws.wrench(model, meas, l_in, laws.leader_gains, laws.n_agents).total.sum(axis=0)
    if laws.observer is not None:
        fw = laws.wrench(
            model, meas, laws.observer.control_inputs(follower_state, meas), laws.follower_gains, laws.n_agents
        ).total
        if laws.follower_actuation == "force":
            F = attachment_forces(model, meas.R, fw)
            w = w + np.einsum("nij,nj->i", adjoint_transpose(meas.R, model.attachment_m), F)
        else:
            w = w + fw.sum(axis=0)
    return w


def true_accel(laws, model, meas, ref, follower_state) -> np.ndarray:
    """nu_dot of the full model (2-2) under every agent's command."""
    return accel_full(model, meas.nu, total_wrench(laws, model, meas, ref, follower_state))


def pytest_collection_modifyitems(config, items) -> None:
    """A test that flies real PX4 starts its processes: every ``px4`` test is a ``sitl`` test too, so that
    ``-m 'not sitl'`` (the quick loop) leaves them out with the rest."""
    for item in items:
        if item.get_closest_marker("px4") is not None:
            item.add_marker(pytest.mark.sitl)
