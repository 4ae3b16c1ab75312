"""Synthetic BOP datasets from CAD models: rendering, scene layout, sensor noise, demo objects."""
