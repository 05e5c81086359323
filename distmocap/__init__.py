"""distmocap: distributed 3D marker reconstruction for passive-marker optical motion capture."""

__version__ = "0.1.0"
