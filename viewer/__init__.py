"""Browser viewer (viser) for live and recorded warpfiber runs."""
