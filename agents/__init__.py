"""What runs aboard each UAV: the control and consensus laws (``agents.laws``), the payload-state estimation, and
the agent process (``towline agent``) that links them to its own vehicle over MAVLink and to the payload stream."""
