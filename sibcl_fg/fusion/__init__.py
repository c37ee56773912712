"""sibcl_fg.fusion: see the module docstrings."""
