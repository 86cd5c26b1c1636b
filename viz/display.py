"""Is there a display for rerun's native viewer?  (No rerun import here: the CLI asks
at parse time, before any simulation, and the core never imports rerun.)"""

from __future__ import annotations

import os
import sys

__all__ = ["display_available", "DISPLAY_VARS"]

# what rerun's native viewer (winit) looks for on Linux and the BSDs
DISPLAY_VARS = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")


def display_available(environ=None, platform: str | None = None) -> bool:
    """True if rerun's native viewer has somewhere to open its window: always on macOS
    and Windows; elsewhere (Linux, the BSDs) when DISPLAY (X11) or WAYLAND_DISPLAY /
    WAYLAND_SOCKET (Wayland) is set and not empty.  It does not try to connect: a
    variable naming a dead X server still counts (the viewer then reports it)."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith(("win", "cygwin", "msys")):
        return True
    return any(environ.get(v) for v in DISPLAY_VARS)
