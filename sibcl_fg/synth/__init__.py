"""sibcl_fg.data.synthetic: see the module docstrings."""
