"""Pure estimation algorithms: no drivers, no pymavlink, no mujoco (tested)."""
