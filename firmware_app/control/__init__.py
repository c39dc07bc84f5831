"""Pure control algorithms: no drivers, no pymavlink, no mujoco (tested)."""
