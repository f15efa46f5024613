"""cellctl: eyes and a closed loop for robot additive-manufacturing cells."""

__version__ = "0.1.0"
