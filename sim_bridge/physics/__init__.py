"""Physics: the payload rigid body, the towing multibody system (cables, point-mass UAVs, the winch leader's
body) and the JSBSim multirotors."""
