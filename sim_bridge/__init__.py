"""What is simulated: payload, cables and vehicles, and (later) the real-time server."""
