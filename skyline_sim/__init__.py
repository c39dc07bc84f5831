"""MuJoCo hardware-in-the-loop simulator for skyline-gimbal.

It imports mujoco; the firmware never does."""
