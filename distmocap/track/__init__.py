"""Trajectories: reconstructed points linked over time (docs/tracking.md)."""

from .params import TrackingParams
from .tracker import TrackedFrame, Tracker

__all__ = ["TrackedFrame", "Tracker", "TrackingParams"]
