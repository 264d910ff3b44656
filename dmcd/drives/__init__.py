"""The drive interface and its backends (direct: the plant in memory; CANopen: a later issue)."""

from dmcd.drives.interface import DrivePair, Feedback

__all__ = ["DrivePair", "Feedback"]
