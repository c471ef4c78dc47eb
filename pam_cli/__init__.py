"""The project's command lines: ``evaluate`` (``pam-evaluate``), ``train`` (``pam-train``) and ``fit_koopman``
(``pam-fit-koopman``), also run from a clone as ``python evaluate.py``, ``python train.py`` and ``python fit_koopman.py``.

The application layer: it composes :mod:`pam_envs`, :mod:`controllers` and :mod:`training`, which import none of it.
"""

__all__ = ()
