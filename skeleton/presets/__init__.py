"""Preset body models as JSON files (lengths for a subject 1 m tall); data only, no code."""
