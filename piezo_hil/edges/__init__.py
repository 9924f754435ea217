"""Edges and formats: everything that enters or leaves (config, commands, model and run files, telemetry, the driver seam), validated with pydantic."""
