"""Towline's shared model and contracts, below everything else (the agents, the simulator and the mission layer
import it; it imports none of them): attitude math, the payload rigid body, cable and winch geometry, the scenario
schema, the port plan, the message contracts and MAVLink signing on bytes, exit reasons, network-fault logic; no
sockets, only small file helpers (scenarios, keys, JSON written whole)."""
