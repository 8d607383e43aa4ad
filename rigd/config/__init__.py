"""The config: loading and overlays, the sections, provenance."""
