"""sibcl_fg.data: see the module docstrings."""
