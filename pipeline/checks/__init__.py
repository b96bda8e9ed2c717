"""Checks on results: golden frames, integrator studies and the benchmark."""
