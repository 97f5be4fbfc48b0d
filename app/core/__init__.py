"""Settings and errors shared by every layer above the geometry and the detector."""
