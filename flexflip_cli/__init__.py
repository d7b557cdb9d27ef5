"""flexflip: run, record and fit flex-and-flip grasping experiments."""

__version__ = "0.1.0"
