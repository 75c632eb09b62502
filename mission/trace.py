"""The study's time-series file ``trace.npz`` (documented in docs/trace.md).

Arrays are decimated from the control rate to ``rates.trace_rate_hz``; a
benchmark run, when present, is stored beside the main run with the prefix
``benchmark_``.  ``meta`` is a JSON string with the scenario name, law family, step
time and the array layout version.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mission.lockstep import StudyResult, TowingSeries
from towline.jsonfile import write_atomic

TRACE_VERSION = 1


def _towing_arrays(towed: TowingSeries | None, idx: np.ndarray, prefix: str) -> dict[str, np.ndarray]:
    """Towing runs (chapters 5-6) add their series (``TowingSeries``, docs/trace.md) and the attachment points."""
    if towed is None:
        return {}
    return {**{f"{prefix}{k}": v[idx] for k, v in towed.series().items()}, f"{prefix}attach_m": towed.attach_m}


def _arrays(res: StudyResult, prefix: str) -> dict[str, np.ndarray]:
    sc = res.scenario
    every = max(1, int(round(sc.rates.control_rate_hz / sc.rates.trace_rate_hz)))
    idx = np.arange(0, res.t_s.size, every)
    if idx[-1] != res.t_s.size - 1:
        idx = np.append(idx, res.t_s.size - 1)  # always keep the final state
    s = res.state[idx]
    return {
        f"{prefix}t_s": res.t_s[idx],
        f"{prefix}payload_quat_wxyz": s[:, 0:4],
        f"{prefix}payload_position_m": s[:, 4:7],
        f"{prefix}payload_omega_rad_s": s[:, 7:10],
        f"{prefix}payload_velocity_m_s": s[:, 10:13],
        f"{prefix}payload_mrp": res.mrp[idx],
        f"{prefix}reference_mrp": res.ref[idx, :3],
        f"{prefix}reference_position_m": res.ref[idx, 3:],
        f"{prefix}leader_wrench": res.leader_wrench[idx],
        f"{prefix}leader_feedback_wrench": res.leader_feedback[idx],
        f"{prefix}leader_error6": res.leader_error6[idx],
        f"{prefix}follower_estimate6": res.estimates[idx],
        f"{prefix}follower_command": res.follower_command[idx],
        **_towing_arrays(res.towing, idx, prefix),
    }


def write_trace(path: Path, res: StudyResult, bench: StudyResult | None = None, mode: str = "study") -> None:
    sc = res.scenario
    arrays = _arrays(res, "")
    if bench is not None:
        arrays.update(_arrays(bench, "benchmark_"))
    meta = {
        "version": TRACE_VERSION,
        "scenario": sc.name,
        "law_family": sc.law.family,
        "follower_actuation": sc.agents.follower_actuation,
        "step_time_s": sc.reference.step_time_s,
        "n_leaders": sc.agents.n_leaders,
        "n_followers": sc.agents.n_followers,
        "mode": mode,
        "leader_kind": sc.agents.leader_kind,
        "cable_length_m": sc.cables.length_m,
    }
    if sc.agents.leader_kind == "winch":
        w = sc.winch_leader
        meta["winch_attach_leader_radius_m"] = w.attach_leader_radius_m
        meta["winch_attach_payload_radius_m"] = w.attach_payload_radius_m
        meta["payload_cog_offset_m"] = list(sc.payload.cog_offset_m)
    if sc.towed:
        from agents.laws.setup import agent_layout

        lay = agent_layout(sc)
        meta["leader_rows"] = [int(i) for i in lay.leader_rows]
        meta["follower_rows"] = [int(i) for i in lay.follower_rows]
    meta["payload_radius_m"] = sc.payload.radius_m
    # whole or not at all: a full disk once left a truncated trace beside a complete summary (issue 15, class 9)
    write_atomic(path, lambda f: np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays))


def read_trace(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    return meta, arrays
