"""``python -m compdesign``."""

from compdesign.cli import entry

entry()
