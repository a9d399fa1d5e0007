"""warpfiber: pseudo-2D DEM of a flexible fiber dragged through a granular bed, in NVIDIA Warp."""
__version__ = "0.1.0"
