"""``python fit_koopman.py``: the command line of :mod:`pam_cli.fit_koopman` (installed as ``pam-fit-koopman``), run from a clone.

Importing this file gives that module itself, so ``import fit_koopman`` and ``python fit_koopman.py`` are the same program.
"""

import sys

import pam_cli.fit_koopman as _command

if __name__ == "__main__":
    sys.exit(_command.cli())
sys.modules[__name__] = _command
