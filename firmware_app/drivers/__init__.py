"""Device drivers. They take their transport as an argument and speak SI at the boundary."""
