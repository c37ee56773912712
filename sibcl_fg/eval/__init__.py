"""sibcl_fg.eval: see the module docstrings."""
