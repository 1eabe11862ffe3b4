"""Readers for what users bring: videos, calibration sidecars, annotation files."""
