"""The one name registry of signals: the names ``reference=`` and ``disturbance=`` accept.

Envs resolve a name here (``gym.make("PAM-v0", reference="steps")``) and so
does the evaluator's scenario registry (:mod:`pam_envs.evaluation.scenarios`):
one list of names for both.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import partial
from typing import cast

import numpy as np
from numpy.typing import ArrayLike

from pam_envs._rebuild import matching, rebuild
from pam_envs.emg import EMGProcessing, EMGReference
from pam_envs.recordings import JointRecording
from pam_envs.references import ArrayReference, RandomReference, ReferenceGenerator, Sine, Step, Steps

__all__ = ["GENERATORS", "REFERENCES", "make_reference"]

REFERENCES: dict[str, Callable[[], ReferenceGenerator]] = {
    "step": Step,
    "steps": Steps,
    "sine": Sine,
    "random": RandomReference,
    "emg": EMGReference,
    "emg-fresh": partial(EMGReference, pool=None),
    "emg-file": EMGReference.from_file,
    "joint-file": JointRecording,
}
"""Signal names, each with the generator of its default settings.

``"emg"`` is simulated EMG through the processing chain, each episode a
segment of a 300 s pool made once per process (:data:`~pam_envs.emg.POOL_SECONDS`);
``"emg-fresh"`` simulates every episode afresh (RL training: the agent never
sees the pool the evaluator scores on); ``"emg-file"`` the shipped 12 s
NinaPro-style recording through the same chain; ``"joint-file"`` a recorded
arm flexion angle (:class:`~pam_envs.recordings.JointRecording`), each
episode a segment of it scaled onto the reference range.
"""


GENERATORS = (Step, Steps, Sine, RandomReference, EMGReference, JointRecording)
"""The generators a saved env spec's dict is read back as (by its fields; ``ArrayReference``'s arrays do not save as JSON)."""


def make_reference(value: str | ReferenceGenerator | ArrayLike, what: str = "reference") -> ReferenceGenerator:
    """Resolve a signal option: a name in :data:`REFERENCES`, a generator, or an array.

    Parameters
    ----------
    value : str, ReferenceGenerator or array_like
        A name (its default generator), a generator (returned as is), or
        samples in physical units (an :class:`~pam_envs.references.ArrayReference`).
    what : str
        What the value is (``reference``, ``disturbance``), for messages.

    Returns
    -------
    ReferenceGenerator
        The generator the env draws each episode's signal from.

    Raises
    ------
    ValueError
        For an unknown name; the message lists the valid names.
    TypeError
        For a value that is neither a name, a generator nor numbers (a dict, ...).
    """
    if isinstance(value, ReferenceGenerator):
        return value
    if isinstance(value, str):
        try:
            factory = REFERENCES[value]
        except KeyError:
            raise ValueError(f"unknown {what} {value!r}; valid names are {sorted(REFERENCES)}") from None
        return factory()
    if isinstance(value, Mapping):  # a generator's fields, as a saved env spec holds them (EnvSpec.to_json)
        kind = matching(GENERATORS, value)
        if kind is None:
            raise TypeError(
                f"`{what}` must be a signal name, a ReferenceGenerator or an array of samples, got a dict {value!r} "
                f"(a dict is read as the fields of one of {[k.__name__ for k in GENERATORS]})"
            )
        return cast(ReferenceGenerator, rebuild(kind, value, nested=(EMGProcessing,)))
    try:
        samples = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an int past float's range
        raise ValueError(f"`{what}` samples must be finite numbers, got one beyond float's range (1.8e308)") from None
    except (TypeError, ValueError):
        raise TypeError(f"`{what}` must be a signal name, a ReferenceGenerator or an array of samples, got {value!r}") from None
    return ArrayReference(samples)
