"""twin: driving video to a per-frame 3D digital twin of the road scene."""

__version__ = "0.1.0"
