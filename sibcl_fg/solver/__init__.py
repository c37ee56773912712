"""sibcl_fg.solver: see the module docstrings."""
