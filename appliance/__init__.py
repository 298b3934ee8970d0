"""Nocturne: privacy-preserving nocturnal seizure monitor (depth from one camera, geometry only)."""

__version__ = "0.1.0"
