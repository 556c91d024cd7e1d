"""ndst-app: Neural Driving Style Transfer as an interactive app."""

__version__ = "0.1.0"
