"""Benchmarks: physics, sensors, perception, the closed loop and sweeps on this machine."""
