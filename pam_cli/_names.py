"""What a command line calls itself: ``evaluate.py`` run from a clone, ``pam-evaluate`` installed."""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["program_name"]


def program_name(script: str, command: str) -> str:
    """``command`` when the console command runs (``sys.argv[0]`` ends in it), else ``script``.

    Parameters
    ----------
    script : str
        ``"evaluate.py"``.
    command : str
        ``"pam-evaluate"``.

    Returns
    -------
    str
    """
    return command if Path(sys.argv[0]).name == command else script
