"""The UDP port plan of a run of embedded autopilots: every port it uses, checked as a whole before any socket
(issue 15).  The ports' defaults and the per-vehicle port rule are ``towline.wiring``'s; this is the check that a
plan with moved ports still gives every use a port of its own."""

from __future__ import annotations

from towline.scenario import Scenario, ScenarioError

MAX_INSTANCES = 254  # sysid i + 1 of vehicle i is 1..254 (255: a GCS)


def port_plan(n_vehicles: int, *, payload_stream: int, monitor: int, gcs: int, offboard_local_base: int,
              offboard_remote_base: int, offboard_remote_high_base: int, gcs_local_base: int,
              command: int | None = None) -> dict[int, str]:  # fmt: skip
    """Every UDP port a run of ``n_vehicles`` embedded autopilots uses (port -> what it is), checked as a whole
    (issue 15): from 71 vehicles on the standard plan's offboard ports ran into the payload, monitor and command
    ports. Raises ValueError naming the port and its two uses, or a port beyond 65535."""
    from sim_bridge.autopilot import offboard_remote_port

    uses = [("the payload stream", payload_stream), ("the monitoring bus", monitor), ("the GCS port", gcs)]
    if command is not None:
        uses.append(("the GCS command link", command))
    for i in range(n_vehicles):
        uses += [(f"vehicle {i}'s offboard link", offboard_local_base + i),
                 (f"vehicle {i}'s agent", offboard_remote_port(i, offboard_remote_base, offboard_remote_high_base)),
                 (f"vehicle {i}'s GCS link", gcs_local_base + i)]  # fmt: skip
    plan: dict[int, str] = {}
    for what, port in uses:
        if not 0 < port < 65536:
            raise ValueError(f"{what} would be on port {port}: beyond 1..65535")
        if port in plan:
            raise ValueError(f"port {port} would be both {plan[port]} and {what}")
        plan[port] = what
    return plan


def max_vehicles(**ports) -> int:
    """The most vehicles ``port_plan`` allows with these ports (its keyword arguments, not ``n_vehicles``)."""
    for n in range(1, MAX_INSTANCES + 1):
        try:
            port_plan(n, **ports)
        except ValueError:
            return n - 1
    return MAX_INSTANCES


def check_port_plan(sc: Scenario, n_vehicles: int, ports: dict) -> None:
    """``port_plan`` as a ScenarioError naming the scenario's vehicle count and the most the plan allows."""
    try:
        port_plan(n_vehicles, **ports)
    except ValueError as exc:
        key = "vehicles.count" if sc.free_flight else "agents.n_followers"
        raise ScenarioError(
            sc.source,
            key,
            f"{n_vehicles} vehicles do not fit the port plan: {exc}; allowed: at "
            f"most {max_vehicles(**ports)} vehicles with these ports",
        ) from None
