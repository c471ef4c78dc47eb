"""SB3Policy and MLPActor: SB3's own action, faster, and a checked observation."""

import os
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC, TD3

import pam_envs  # noqa: F401
from controllers.agents import load_agent
from controllers.sb3 import MLPActor, ObservationStats, SB3Policy

SHIPPED = "agents/PAM-v0/sac"


def models():
    env = gym.make("PAM-v0")
    torch.manual_seed(0)
    yield "sac", SAC("MlpPolicy", env, seed=0)
    yield "td3", TD3("MlpPolicy", env, seed=0)
    yield "ppo", PPO("MlpPolicy", env, seed=0, n_steps=64, batch_size=64)
    yield (
        "sac-tanh-3-layers",
        SAC("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [32, 16, 8], "activation_fn": torch.nn.Tanh}),
    )


def observations(size, count=64, seed=0):
    # Spread wide enough that tanh saturates and PPO's mean leaves [-1, 1] (the clip is exercised).
    return np.random.default_rng(seed).normal(scale=3.0, size=(count, size)).astype(np.float32)


@pytest.mark.parametrize("name, model", list(models()), ids=lambda v: v if isinstance(v, str) else "")
def test_the_default_forward_is_sb3s_action_bit_for_bit(name, model):
    policy = SB3Policy(model)
    assert policy.actor is not None
    obs = observations(policy.observation_size)
    expected, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(policy.predict(obs)[0], expected)
    for row in obs[:16]:
        assert np.array_equal(policy.predict(row)[0], model.predict(row, deterministic=True)[0])
    assert policy.predict(obs[0])[0].dtype == np.float32


@pytest.mark.parametrize("name, model", list(models()), ids=lambda v: v if isinstance(v, str) else "")
def test_the_numpy_forward_equals_sb3s_action_to_float32_rounding(name, model):
    policy = SB3Policy(model, forward="numpy")
    obs = observations(policy.observation_size, seed=1)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy.predict(obs)[0], expected, rtol=0, atol=1e-5)


def sb3_normalizer(folder):
    with open(Path(folder) / "vecnormalize.pkl", "rb") as stream:
        normalizer = pickle.load(stream)
    normalizer.training = False
    return normalizer


def test_a_shipped_agent_with_its_normalization_is_sb3s_action_on_normalized_observations():
    policy = SB3Policy.load(SHIPPED)
    assert isinstance(policy.normalizer, ObservationStats)  # read from vecnormalize.npz: no pickle
    obs = observations(policy.observation_size, seed=2) * 0.02
    normalized = sb3_normalizer(SHIPPED).normalize_obs(obs).astype(np.float32)
    assert np.array_equal(policy.predict(obs)[0], policy.model.predict(normalized, deterministic=True)[0])
    assert np.array_equal(SB3Policy.load(SHIPPED, forward="sb3").predict(obs)[0], policy.predict(obs)[0])


def test_plain_statistics_are_read_instead_of_the_pickle_and_act_the_same(tmp_path):
    for name in ("model.zip", "vecnormalize.npz", "args.json"):
        (tmp_path / name).write_bytes(Path(SHIPPED, name).read_bytes())

    class Payload:
        def __reduce__(self):
            return (open, (str(tmp_path / "code-ran"), "w"))

    with open(tmp_path / "vecnormalize.pkl", "wb") as stream:
        pickle.dump(Payload(), stream)  # a pickle that runs code when loaded
    plain = SB3Policy.load(tmp_path)
    assert not (tmp_path / "code-ran").exists()
    obs = observations(plain.observation_size, seed=5) * 0.02
    (tmp_path / "vecnormalize.npz").unlink()
    (tmp_path / "vecnormalize.pkl").write_bytes(Path(SHIPPED, "vecnormalize.pkl").read_bytes())
    assert np.array_equal(plain.predict(obs)[0], SB3Policy.load(tmp_path).predict(obs)[0])
    stats = ObservationStats.load(Path(SHIPPED, "vecnormalize.npz"))
    np.testing.assert_array_equal(stats.mean, sb3_normalizer(SHIPPED).obs_rms.mean)


def test_a_network_mlp_actor_cannot_read_falls_back_to_sb3s_predict_or_refuses_numpy():
    env = gym.make("PAM-v0")
    model = PPO("MlpPolicy", env, seed=0, use_sde=True, n_steps=64, batch_size=64)
    with pytest.raises(TypeError, match="gSDE"):
        MLPActor.from_policy(model.policy)
    policy = SB3Policy(model)
    assert policy.actor is None
    obs = observations(policy.observation_size)
    assert np.array_equal(policy.predict(obs)[0], model.predict(obs, deterministic=True)[0])
    with pytest.raises(TypeError, match="gSDE"):
        SB3Policy(model, forward="numpy")
    with pytest.raises(ValueError, match=r"`forward` must be 'torch', 'numpy' or 'sb3', got 'fast'"):
        SB3Policy(model, forward="fast")


def test_predict_is_checked_like_every_controller():
    policy = SB3Policy.load(SHIPPED)
    size = policy.observation_size
    with pytest.raises(ValueError, match=r"observation must be finite"):
        policy.predict(np.full(size, np.nan))
    with pytest.raises(ValueError, match=r"observation must be finite"):
        policy.predict(np.full(size, np.inf))
    with pytest.raises(ValueError, match=rf"shape \({size},\) or \(n_envs, {size}\) with n_envs >= 1, got \(0, {size}\)"):
        policy.predict(np.zeros((0, size)))
    with pytest.raises(ValueError, match=rf"got \({size + 1},\)"):
        policy.predict(np.zeros(size + 1))
    with pytest.raises(TypeError, match="got a dict"):
        policy.predict({"obs": np.zeros(size)})


def test_a_stochastic_predict_is_sb3s_own():
    policy = SB3Policy.load(SHIPPED)
    obs = observations(policy.observation_size, count=200) * 0.02
    deterministic, _ = policy.predict(obs)
    stochastic, _ = policy.predict(obs, deterministic=False)
    assert np.abs(stochastic - deterministic).max() > 1e-3


def test_an_agent_is_loaded_once_per_process_until_its_file_changes(tmp_path):
    first = load_agent(SHIPPED)
    assert load_agent(SHIPPED) is first
    assert load_agent(os.path.join(SHIPPED, "model.zip")) is not None
    copy = tmp_path / "agent"
    copy.mkdir()
    for name in ("model.zip", "vecnormalize.pkl", "args.json"):
        (copy / name).write_bytes(Path(SHIPPED, name).read_bytes())
    loaded = load_agent(copy)
    assert load_agent(copy) is loaded
    model = copy / "model.zip"
    os.utime(model, ns=(model.stat().st_atime_ns, model.stat().st_mtime_ns + 10**9))
    assert load_agent(copy) is not loaded


def test_an_agent_with_nan_weights_or_statistics_is_refused_at_load(tmp_path):
    policy = SB3Policy.load(SHIPPED)
    with torch.no_grad():
        next(iter(policy.model.policy.actor.parameters()))[0, 0] = float("nan")
    folder = tmp_path / "broken"
    folder.mkdir()
    policy.model.save(folder / "model.zip")
    with pytest.raises(ValueError, match=r"model.zip holds NaN or inf weights in \['actor"):
        SB3Policy.load(folder / "model.zip")
    healthy = tmp_path / "stats"
    healthy.mkdir()
    SB3Policy.load(SHIPPED).model.save(healthy / "model.zip")
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    normalizer = VecNormalize(DummyVecEnv([lambda: gym.make("PAM-v0")]))
    normalizer.obs_rms.var[0] = float("inf")
    normalizer.save(healthy / "vecnormalize.pkl")
    with pytest.raises(ValueError, match=r"VecNormalize statistics .*vecnormalize.pkl hold NaN or inf"):
        SB3Policy.load(healthy)


# ------------------------------------------------------------------------------------------------ SBX (the jax extra)
def sbx_model(name):
    """A fresh SBX model of PAM-v0 (built in the test: JAX compiles, which collection should not pay for)."""
    import jax

    from controllers.sb3 import algorithm_class

    env = gym.make("PAM-v0")
    if name == "sbx-sac":
        return algorithm_class("sbx-sac")("MlpPolicy", env, seed=0, policy_kwargs={"net_arch": [64, 64]})
    if name == "sbx-tqc":
        return algorithm_class("sbx-tqc")("MlpPolicy", env, seed=0)
    return algorithm_class("sbx-sac")(
        "MlpPolicy", env, seed=1, policy_kwargs={"net_arch": [32, 16, 8], "activation_fn": jax.nn.tanh}
    )


@pytest.mark.parametrize(
    "name",
    # Each model costs 5-12 s of JAX compilation: TQC and the other architecture run with the slow tests.
    ["sbx-sac", pytest.param("sbx-tqc", marks=pytest.mark.slow), pytest.param("sbx-sac-tanh-3-layers", marks=pytest.mark.slow)],
)
def test_an_sbx_actor_is_read_into_the_same_forward_and_equals_sbxs_action_to_float32_rounding(name):
    model = sbx_model(name)
    # SBX's own predict (jax, float32) against MLPActor's torch and numpy forwards of its flax weights: equal to
    # float32 rounding, not bit for bit (two libraries' matrix products). Observations saturate tanh.
    for forward in ("torch", "numpy"):
        policy = SB3Policy(model, forward=forward)
        assert policy.actor is not None
        obs = observations(policy.observation_size, seed=2)
        expected, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(policy.predict(obs)[0], expected, rtol=0, atol=1e-5)
        assert np.abs(expected).max() > 0.5  # the squash and the rescale are exercised, not only near zero


def test_an_sbx_agent_saves_loads_through_sb3policy_and_refuses_nan_weights(tmp_path):
    import json

    import jax

    model = sbx_model("sbx-sac")
    model.save(tmp_path / "model.zip")
    (tmp_path / "args.json").write_text(json.dumps({"env": "PAM-v0", "algo": "sbx-sac"}))
    policy = SB3Policy.load(tmp_path)
    assert type(policy.model).__module__.startswith("sbx") and policy.info["algo"] == "sbx-sac"
    obs = observations(policy.observation_size)
    np.testing.assert_allclose(policy.predict(obs)[0], model.predict(obs, deterministic=True)[0], atol=1e-5)
    params = model.policy.actor_state.params
    broken = jax.tree_util.tree_map(lambda a: a.at[(0,) * a.ndim].set(np.nan) if a.ndim == 2 else a, params)
    model.policy.actor_state = model.policy.actor_state.replace(params=broken)
    model.save(tmp_path / "model.zip")
    with pytest.raises(
        ValueError, match=r"model.zip holds NaN or inf weights in \['actor.Dense_0.kernel', 'actor.Dense_1.kernel'"
    ):
        SB3Policy.load(tmp_path)


def test_without_sbx_an_sbx_algorithm_names_the_extra_to_install(monkeypatch):
    import sys

    from controllers.sb3 import algorithm_class

    monkeypatch.setitem(sys.modules, "sbx", None)  # import sbx raises ModuleNotFoundError
    with pytest.raises(ModuleNotFoundError, match=r'sbx-tqc is SBX.s .* pip install "pam-envs\[jax\]" \(or train SB3.s tqc'):
        algorithm_class("sbx-tqc")
    with pytest.raises(ValueError, match=r"unknown algorithm 'sbx-ppo'; valid are \['ppo', 'sac', 'td3', 'sbx-sac', 'sbx-tqc'\]"):
        algorithm_class("sbx-ppo")
