"""Crash-safe recorders: what they have flushed stays readable after kill -9 or a power cut."""
