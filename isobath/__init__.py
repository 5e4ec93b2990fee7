"""isobath: locate an isobath with an AUV in real time, with a performance guarantee."""

__version__ = "0.1.0"
