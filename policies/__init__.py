"""Fusion policies: the FusionPolicy protocol, HyDRA and learned routers; see DESIGN.md."""
