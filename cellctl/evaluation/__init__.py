"""Accuracy evaluations of the profiler against synthetic ground truth.

Shared by `cellctl demo` and the scripts in benchmarks/ so that both print the same numbers.
"""
