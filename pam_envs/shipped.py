"""Where the shipped files are: the trained agents, the fitted models and the hyperparameter files.

They live in one folder, ``agents/<env>/<name>/``, ``models/<env>/`` and ``hyperparams/*.yml`` beneath it
(:func:`shipped_root`): a clone's own folder, or the copy a wheel installs under ``<prefix>/share/pam-envs``, or a
folder of your choice named by the ``PAM_ENVS_DATA`` environment variable.
"""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

__all__ = ["DATA_VARIABLE", "SHARE", "shipped_root"]

DATA_VARIABLE = "PAM_ENVS_DATA"
"""The environment variable naming a folder of your own that holds ``agents/``, ``models/`` and ``hyperparams/``."""
SHARE = Path("share") / "pam-envs"
"""Where a wheel installs them, below the install scheme's data path (``sys.prefix`` in a virtualenv)."""
_SHIPPED = ("agents", "models", "hyperparams")


def _holds_them(folder: Path) -> bool:
    return any((folder / name).is_dir() for name in _SHIPPED)


def shipped_root() -> Path:
    """The folder holding ``agents/``, ``models/`` and ``hyperparams/``, looked for in this order.

    1. ``$PAM_ENVS_DATA``, when set (it must exist);
    2. the source checkout the package was imported from (a clone, or an editable install), when it holds them;
    3. an installed wheel's copy, ``<data>/share/pam-envs`` of the install scheme (``sys.prefix`` in a virtualenv),
       or of the user scheme for ``pip install --user``.

    Returns
    -------
    Path

    Raises
    ------
    FileNotFoundError
        If ``$PAM_ENVS_DATA`` names no folder, or none of the places holds the files.
    """
    chosen = os.environ.get(DATA_VARIABLE)
    if chosen:
        folder = Path(chosen).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(
                f"{DATA_VARIABLE}={chosen} is no folder; point it at one holding agents/, models/ or hyperparams/"
            )
        return folder
    checkout = Path(__file__).resolve().parent.parent
    if _holds_them(checkout) and (checkout / "pam_envs").is_dir():
        return checkout
    schemes = [sysconfig.get_path("data"), sysconfig.get_path("data", sysconfig.get_preferred_scheme("user"))]
    for data in schemes:
        if data and _holds_them(Path(data) / SHARE):
            return Path(data) / SHARE
    raise FileNotFoundError(
        f"no shipped agents, models or hyperparameter files: not in this checkout ({checkout}) nor in "
        f"{[str(Path(d) / SHARE) for d in schemes if d]}; reinstall pam-envs, or set {DATA_VARIABLE} to a folder holding them"
    )
