"""Whether a GUI window can open here (PyBullet's GUI kills the interpreter when it cannot)."""

from __future__ import annotations

import os
import sys

__all__ = ["gui_unavailable"]


def gui_unavailable() -> str | None:
    """Why PyBullet's GUI cannot open here (None when it can, as far as can be told).

    On Linux and the BSDs the GUI needs an X display: ``DISPLAY`` must be set and, for a
    local display ``:N``, its socket ``/tmp/.X11-unix/XN`` must exist (PyBullet kills the
    interpreter without a Python exception when it cannot connect). Remote displays
    (``host:N``) and other platforms are trusted.
    """
    if not sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return None
    display = os.environ.get("DISPLAY", "")
    if not display:
        return "no display: DISPLAY is not set"
    host, _, number = display.partition(":")
    number = number.split(".")[0]
    if host in ("", "unix") and number.isdigit():
        if not os.path.exists(f"/tmp/.X11-unix/X{number}"):
            return f"no X server at DISPLAY={display!r} (/tmp/.X11-unix/X{number} is missing)"
    return None
