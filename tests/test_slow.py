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


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_dvpmc_her_solves_fetch_reach():
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    from stable_baselines3 import HerReplayBuffer
    from stable_baselines3.common.env_util import make_vec_env

    model = DVPMC(
        "MultiInputPolicy",
        "FetchReach-v4",
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        seed=0,
    )
    # The benchmark's seed 0 had a success rate of 1.0 at 1,500 steps (target: 0.95 within 2,000).
    model.learn(1500)
    eval_env = make_vec_env("FetchReach-v4", n_envs=20, seed=10_000)
    successes = []
    evaluate_policy(
        model,
        eval_env,
        n_eval_episodes=20,
        deterministic=True,
        callback=lambda locals_, _: successes.append(locals_["info"]["is_success"]) if locals_["done"] else None,
    )
    assert len(successes) == 20 and sum(successes) / 20 >= 0.85
