"""``python -m compdesign``."""

from .cli import entry

entry()
