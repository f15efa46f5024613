"""Capture: frames from the camera thread to the loop, and (to come, issue 4) the scheduler
that turns frames and poses into slices at every mark of arc length."""

from cellctl.capture.slot import LatestFrameSlot, SlotClosed

__all__ = ["LatestFrameSlot", "SlotClosed"]
