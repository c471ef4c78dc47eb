"""``python evaluate.py``: the command line of :mod:`pam_cli.evaluate` (installed as ``pam-evaluate``), run from a clone.

Importing this file gives that module itself, so ``import evaluate`` and ``python evaluate.py`` are the same program.
"""

import sys

import pam_cli.evaluate as _command

if __name__ == "__main__":
    sys.exit(_command.cli())
sys.modules[__name__] = _command
