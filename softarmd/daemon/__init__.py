"""The softarm daemon process: configuration, start-up and the real-time loop."""
