"""skyline-gimbal's composition root: the `skyline-gimbal` console script puts the
firmware's commands (`firmware_app.cli`) and the simulator's (`skyline_sim.cli`) behind one
command line. Nothing below imports this package."""
