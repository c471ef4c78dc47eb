"""Training the RL side of the comparison: above ``pam_envs`` and ``controllers``, imported by neither.

``config`` (:class:`TrainArgs`, one run's arguments), ``run`` (its checks and
:func:`~training.run.train`), ``callbacks`` (the project's periodic
evaluation that keeps the best agent, checkpoints), ``scoring`` (how an agent
is scored while it trains, and MPC's and LQR's scores on the same episodes),
``saving`` (the agents a run writes), ``zoo`` (rl-zoo3's hyperparameter
files), ``seeds`` and ``search`` (several seeds, a hyperparameter search, on
Ray Tune through ``tune``), ``curves`` (learning curves) and ``wrappers``
(:class:`~training.wrappers.FilteredActions`: the safety filter in the loop).
``train.py`` parses and hands over.
"""

from training.config import TrainArgs

__all__ = ["TrainArgs"]
