"""Meshes in and out: reading without reordering, welding, normalising, decimating, topology."""
