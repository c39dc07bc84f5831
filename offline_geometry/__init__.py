"""Offline 3D geometry: registration, focal-stack depth, SDF reconstruction."""
