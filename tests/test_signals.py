import numpy as np
import pytest

from pam_envs.emg import EMGReference
from pam_envs.references import ArrayReference, ReferenceSpec, Step
from pam_envs.signals import REFERENCES, make_reference


def spec(n=1001, dt=0.01, low=0.005, high=0.055, start=0.0351, max_rate=0.1):
    return ReferenceSpec(n, dt, np.array([low]), np.array([high]), np.array([start]), np.array([max_rate]))


@pytest.mark.parametrize("name", sorted(REFERENCES))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_named_references_stay_in_range_and_are_reproducible(name, seed):
    generator = make_reference(name)
    a = generator.generate(spec(), np.random.default_rng(seed))
    b = generator.generate(spec(), np.random.default_rng(seed))
    c = generator.generate(spec(), np.random.default_rng(seed + 100))
    assert a.shape == (1001, 1)
    assert a.min() >= 0.005 and a.max() <= 0.055, (a.min(), a.max())
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_every_name_is_a_signal_of_the_env_and_a_scenario_of_the_evaluator():
    from pam_envs.evaluation import SCENARIOS

    assert set(REFERENCES) == {"step", "steps", "sine", "random", "emg", "emg-fresh", "emg-file", "joint-file"}
    assert set(SCENARIOS) == {*REFERENCES, "stress"}, (
        "one registry: the evaluator's scenarios are the envs' signal names, and the stress test"
    )
    assert isinstance(make_reference("emg-file"), EMGReference) and make_reference("emg-file").source != "simulated"


def test_generators_and_arrays_pass_through_and_unknown_names_list_the_valid_ones():
    step = Step(level=0.02)
    assert make_reference(step) is step
    assert isinstance(make_reference([0.01, 0.02]), ArrayReference)
    with pytest.raises(
        ValueError,
        match=r"unknown reference 'ramp'; valid names are \['emg', 'emg-file', 'emg-fresh', 'joint-file', 'random', 'sine', 'step', 'steps'\]",
    ):
        make_reference("ramp")
