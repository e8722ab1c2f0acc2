"""Experiment configurations shipped with the package (YAML differences from the defaults)."""
