"""Warp kernels of warpfiber, one module per pipeline stage."""
