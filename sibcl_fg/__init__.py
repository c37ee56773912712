"""sibcl_fg: satellite-image based cross-view localization (SIBCL) with GTSAM fusion."""

__version__ = "0.1.0"
