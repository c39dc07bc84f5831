"""Helpers shared by registration, focal-stack depth and reconstruction."""
