"""pointworld: a 3D world model that predicts full-scene point flows from RGB-D and robot actions."""

__version__ = "0.1.0"
