"""The ``risk-plugin`` command line."""
