"""sibcl_fg.odometry: see the module docstrings."""
