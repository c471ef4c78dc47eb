"""The evaluator's scenarios: one per signal name of :mod:`pam_envs.signals`, the one registry of references."""

from __future__ import annotations

from dataclasses import dataclass

from pam_envs.references import ReferenceGenerator
from pam_envs.signals import REFERENCES, make_reference

__all__ = ["DEFAULT_SCENARIOS", "SCENARIOS", "Scenario", "scenario"]


@dataclass(frozen=True)
class Scenario:
    """A named reference the evaluator runs every controller on.

    Parameters
    ----------
    name : str
        A signal name of :data:`pam_envs.signals.REFERENCES`.
    step_metrics : bool
        Whether the episode is a single step, scored with rise time, overshoot and settling time too.
    """

    name: str
    step_metrics: bool = False

    def reference(self) -> ReferenceGenerator:
        """A fresh generator of this scenario's reference.

        Returns
        -------
        ReferenceGenerator
        """
        return make_reference(self.name)


SCENARIOS: dict[str, Scenario] = {name: Scenario(name, step_metrics=name == "step") for name in REFERENCES}
"""Every scenario, by name: exactly the signal names the envs accept."""

DEFAULT_SCENARIOS: tuple[str, ...] = ("step", "steps", "sine", "emg", "emg-file")
"""The scenarios of ``python evaluate.py``, in the order tables list them."""


def scenario(name: str) -> Scenario:
    """Look a scenario up by name.

    Parameters
    ----------
    name : str

    Returns
    -------
    Scenario

    Raises
    ------
    ValueError
        For an unknown name; the message lists the valid ones.
    """
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios are {list(SCENARIOS)}") from None
