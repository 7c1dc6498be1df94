"""Long learning checks, deselected by default (run with ``pytest -m slow``)."""

import gymnasium as gym
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_dvpmc import DVPMC


@pytest.mark.slow
@pytest.mark.timeout(3600)  # minutes of planning on a busy 2-core machine
def test_dvpmc_solves_inverted_pendulum():
    model = DVPMC(
        "MlpPolicy",
        "InvertedPendulum-v5",
        seed=0,
    )
    # The benchmark target: the threshold within 3,000 env steps (defaults, fixed seed).
    model.learn(3000)
    eval_env = Monitor(gym.make("InvertedPendulum-v5"))
    eval_env.reset(seed=1)
    mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=5, deterministic=True)
    assert mean_return >= 900.0
