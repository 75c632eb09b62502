"""What is simulated: the physics of payload, cables and vehicles, the embedded PX4-compatible autopilots, the
payload's sensor stream, and the real-time server (``towline sim``) that steps them, or drives PX4 SITL over HIL."""
