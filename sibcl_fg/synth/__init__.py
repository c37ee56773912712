"""sibcl_fg.synth: see the module docstrings."""
