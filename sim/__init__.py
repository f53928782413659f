"""Software-in-the-loop: the simulated plant, its sensors, scenarios and the mock autopilot."""
