"""Visual place recognition: the shared library that the CLI, the services and the tests import."""

__version__ = "0.1.0"
