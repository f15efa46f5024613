"""Simulation: synthetic bead surfaces now; the process and cell simulators build on them."""
