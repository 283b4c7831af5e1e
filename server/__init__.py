"""PSN Lab server: studies of learning-aware shared autonomy in the browser."""

__version__ = "0.1.0"
