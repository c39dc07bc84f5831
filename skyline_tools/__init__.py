"""Developer tools shipped with skyline-gimbal."""
