"""mocaptools: offline toolkit for tracking motion capture with pan-tilt cameras."""

__version__ = "0.1.0"
