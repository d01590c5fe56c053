"""Whether a Ctrl-C has been taken in hand: the command line re-delivers one that Python lost.

A SIGINT becomes a ``KeyboardInterrupt`` wherever the main thread happens to be; raised inside a callback whose
exceptions Python ignores (a weak-reference callback of the import system, a ``__del__``), it is printed as
"Exception ignored" and lost, and the command would run on.  Code that handles a ``KeyboardInterrupt`` says so
here (:func:`acknowledge`); the command line delivers the interrupt again until somebody has.
"""

from __future__ import annotations

import threading

__all__ = ["acknowledge", "acknowledged", "reset"]

_TAKEN = threading.Event()


def acknowledge() -> None:
    """A ``KeyboardInterrupt`` has reached code that handles it."""
    _TAKEN.set()


def acknowledged() -> bool:
    """Whether one has since the last :func:`reset`."""
    return _TAKEN.is_set()


def reset() -> None:
    """Forget an earlier interrupt (a new command starts)."""
    _TAKEN.clear()
