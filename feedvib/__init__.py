"""feedvib: vibration-free point-to-point moves of feed axes."""

__version__ = "0.1.0"
