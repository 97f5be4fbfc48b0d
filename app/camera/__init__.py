"""The camera profile: its schema, its compilation into numpy geometry, its store (the
calibrations folder, atomic writes with a bounded history) and a synthetic scene rendered
through it."""
