"""SB3 experts with tiny budgets: the presets build real models that train and act."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3 import DDPG, SAC

from capctl.agents import experts
from capctl.config import load_matrix


@pytest.fixture(scope="module")
def matrix():
    return load_matrix()


def test_linear_schedule_is_the_papers():
    s = experts.linear_schedule(1e-3, 1e-4)
    assert s(1.0) == pytest.approx(1e-3) and s(0.0) == pytest.approx(1e-4) and s(0.5) == pytest.approx(5.5e-4)


@pytest.mark.parametrize(("algo", "cls"), [("sac", SAC), ("ddpg", DDPG)])
def test_presets_build_and_train(matrix, algo, cls):
    spec = matrix.env_spec("2", reward="previous", profile="smoke")
    model = experts.build_model(matrix.algorithm(algo), experts.make_env(spec), seed=0, buffer_size=1000,
                                learning_starts=50)
    assert isinstance(model, cls)
    assert model.batch_size == 64 and model.train_freq.frequency == 1 and model.gradient_steps == 1
    assert model.lr_schedule(1.0) == pytest.approx(1e-3)
    experts.train(model, 120)
    assert model.num_timesteps == 120


def test_policy_function_matches_predict(matrix):
    spec = matrix.env_spec("1", profile="smoke")
    for algo in ("sac", "ddpg"):
        model = experts.build_model(matrix.algorithm(algo), experts.make_env(spec), seed=1, buffer_size=1000)
        obs = np.random.default_rng(0).normal(size=(6, model.observation_space.shape[0])).astype(np.float32)
        fast = experts.policy_function(model)(obs)
        slow = model.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-6)
        assert fast.shape == (6, 3) and np.all(np.abs(fast) <= 1.0)
