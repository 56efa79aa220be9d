"""qcsane's version, in a module that imports nothing: any layer may read it without importing the package."""

__version__ = "0.1.0"
