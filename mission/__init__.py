"""What is flown: scenarios, gain design, the study runner, metrics, reports, the CLI."""
