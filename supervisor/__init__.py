"""Supervisor: phase machine, halting, in-process training, CLI, bus runtime."""
