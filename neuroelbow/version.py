"""The package's version, in a module of its own: every layer may read it without
importing the package's facade (neuroelbow/__init__.py, which imports the layers)."""

__version__ = "0.2.0"
