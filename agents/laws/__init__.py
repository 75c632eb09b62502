"""Control and consensus laws: pure functions of (time, measurements, own state, parameters)."""
