"""The package version, in a module of its own: every part that stamps its outputs
imports it from here, so none of them imports the package's ``__init__`` (whose lazy
API would make every part depend on every other)."""

__version__ = "0.1.0"
