"""Physics: the payload rigid body (and, later, cables and vehicles)."""
