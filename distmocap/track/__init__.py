"""Trajectories: reconstructed points linked over time (docs/tracking.md)."""

from .tracker import TrackedFrame, Tracker

__all__ = ["TrackedFrame", "Tracker"]
