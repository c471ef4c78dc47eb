"""``python train.py``: the command line of :mod:`pam_cli.train` (installed as ``pam-train``), run from a clone.

Importing this file gives that module itself, so ``import train`` and ``python train.py`` are the same program.
"""

import sys

import pam_cli.train as _command

if __name__ == "__main__":
    sys.exit(_command.cli())
sys.modules[__name__] = _command
