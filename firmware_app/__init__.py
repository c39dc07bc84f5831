"""skyline-gimbal firmware: a deterministic, firmware-style real-time gimbal loop."""

__version__ = "0.1.0"
