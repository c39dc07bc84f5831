"""Offline 3D geometry (issues 8-10): registration, focal-stack depth, SDF reconstruction."""
