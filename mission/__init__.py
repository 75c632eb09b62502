"""What is flown: the shipped scenarios, gain design, the lockstep study and sweeps, the ``towline run`` launcher
of the SITL processes, the ground-station monitor, metrics, traces, reports and the ``towline`` CLI."""
