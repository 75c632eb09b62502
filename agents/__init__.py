"""What runs aboard each UAV: the laws, the payload-state estimation, the agent process."""
