"""The one exception type render raises for bad input, so callers can map it to their own error.

render never imports risk_plugin; the plugin catches :class:`RenderError` (a ``ValueError``) and
turns it into its one-line user error.
"""
from __future__ import annotations


class RenderError(ValueError):
    """Bad input to the renderer (net file, vehicle id, renderer choice); the message is one line."""
