"""sibcl_fg.models: see the module docstrings."""
