"""The error every calibration step raises when its input cannot give a trustworthy result."""

from __future__ import annotations


class CalibrationError(ValueError):
    """A calibration input that cannot give a trustworthy result; the message says why."""
