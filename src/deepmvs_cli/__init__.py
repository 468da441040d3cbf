"""DeepMVS multi-view stereo command-line tool."""

__version__ = "0.1.0"
