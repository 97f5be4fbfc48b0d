"""mohe — monocular object height estimation (MOHE-Net) as a service."""

__version__ = "0.1.0"
