"""DVPMC's ``value_learner="sac"``: an SB3 SAC actor-critic, trained on the replay buffer, ends the planner's scores."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger

from sb3_dvpmc import DVPMC

from .test_value import CLOSED_FORM, GAMMA, TRANSITIONS, A, B, C, ChainEnv, fill, make_model

# A near-zero fixed entropy coefficient: the soft Q-values are then the chain's plain values.
SAC_CHAIN = {
    "value_learner": "sac",
    "sac_kwargs": {"ent_coef": 1e-6, "learning_rate": 3e-3, "tau": 0.05, "policy_kwargs": {"net_arch": [64, 64]}},
}


def make_sac_model(**kwargs) -> DVPMC:
    settings = {**SAC_CHAIN, **kwargs}
    model = make_model(**settings)
    model.policy.actor_critic.set_training_mode(False)
    return model


def sac_values(model: DVPMC) -> np.ndarray:
    with th.no_grad():
        return model.policy.actor_critic_value(th.as_tensor(np.eye(3, dtype=np.float32))).numpy()


def parameters(module: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_sac_value_learner_converges_to_closed_form_values_of_chain():
    model = make_sac_model()
    fill(model, TRANSITIONS, copies=20)
    model.train(gradient_steps=1000, batch_size=32)
    v = sac_values(model)
    np.testing.assert_allclose(v, [CLOSED_FORM[A], CLOSED_FORM[B], CLOSED_FORM[C]], atol=0.3)
    # As for the TD value: truncation as termination would give V(C) = 1, termination ignored V(B) = 6.
    assert v[C] > 3.0
    assert v[B] < 4.0
    assert model._n_updates == 1000
    assert {"train/critic_loss", "train/actor_loss"} <= set(model.logger.name_to_value)


def test_sac_value_learner_trains_the_actor_critic_and_not_the_td_value():
    model = make_sac_model(sac_kwargs={"learning_rate": 1e-3})  # the entropy coefficient learned ("auto")
    fill(model, TRANSITIONS, copies=4)
    actor_critic = model.policy.actor_critic
    value, actor, critic = (parameters(m) for m in (model.policy.value, actor_critic.actor, actor_critic.critic))
    log_ent_coef = model.policy.log_ent_coef.item()
    model.train(gradient_steps=5, batch_size=8)
    assert all(th.equal(p, q) for p, q in zip(value, model.policy.value.parameters(), strict=True))
    assert not all(th.equal(p, q) for p, q in zip(actor, model.policy.actor_critic.actor.parameters(), strict=True))
    assert not all(th.equal(p, q) for p, q in zip(critic, model.policy.actor_critic.critic.parameters(), strict=True))
    assert model.policy.log_ent_coef.item() != log_ent_coef
    assert "train/value_loss" not in model.logger.name_to_value


def test_planner_scores_end_with_the_actor_critics_value():
    model = make_sac_model(horizon=1)
    policy = model.policy
    obs = th.as_tensor(np.eye(3, dtype=np.float32)[:2])
    actions = th.rand(2, 4, 1, 1) * 2 - 1
    with th.no_grad():
        before = policy.make_rollout().score(obs, actions)
        for q_net in policy.actor_critic.critic.q_networks:
            q_net[-1].bias += 10.0  # every Q-value, and so their minimum, rises by 10
        after = policy.make_rollout().score(obs, actions)
        # Raising the TD value model changes nothing: it is not in the score.
        policy.value.net[-1].bias += 100.0
        unchanged = policy.make_rollout().score(obs, actions)
    th.testing.assert_close(after - before, th.full_like(before, GAMMA * 10.0))
    th.testing.assert_close(unchanged, after)


def test_the_sac_actor_proposes_once_it_was_trained():
    model = make_sac_model(prior_fraction=0.5, prior_objective="actor", horizon=2)
    policy = model.policy
    assert policy.prior is None and policy.n_proposals == 2  # half of the population of 4
    seen = []
    plan = policy.planner.plan

    def recording_plan(*args, proposals=None, **kwargs):
        seen.append(proposals)
        return plan(*args, proposals=proposals, **kwargs)

    policy.planner.plan = recording_plan
    obs = np.eye(3, dtype=np.float32)
    model.predict(obs, deterministic=True)
    assert seen[-1] is None  # an untrained actor does not propose
    fill(model, TRANSITIONS, copies=4)
    model.train(gradient_steps=3, batch_size=8)
    model.predict(obs, deterministic=True)
    proposals = seen[-1]
    assert proposals.shape == (3, 2, 2, 1)
    with th.no_grad():
        mean_action = policy.actor_critic.actor(th.as_tensor(obs), deterministic=True)
    # The first proposal of each env starts with the actor's own action, the second with noise on it.
    th.testing.assert_close(proposals[:, 0, 0], mean_action)
    assert not th.allclose(proposals[:, 1, 0], mean_action)


def test_sac_value_learner_travels_with_save_and_load(tmp_path):
    model = make_sac_model(sac_kwargs={"learning_rate": 1e-3, "tau": 0.1})
    fill(model, TRANSITIONS, copies=4)
    model.train(gradient_steps=20, batch_size=8)
    obs = np.eye(3, dtype=np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "sac.zip")
    loaded = DVPMC.load(tmp_path / "sac.zip", env=ChainEnv())
    assert loaded.value_learner == "sac" and loaded.sac_kwargs == {"learning_rate": 1e-3, "tau": 0.1}
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    np.testing.assert_allclose(sac_values(loaded), sac_values(model))
    assert loaded.policy.log_ent_coef.item() == model.policy.log_ent_coef.item()
    # The loaded SAC trains the loaded networks and entropy coefficient, with the saved optimiser states.
    assert loaded._sac.policy is loaded.policy.actor_critic
    assert loaded._sac.log_ent_coef is loaded.policy.log_ent_coef
    assert loaded._sac.tau == 0.1
    for name in ("actor", "critic"):
        saved = getattr(model.policy.actor_critic, name).optimizer.state_dict()["state"]
        restored = getattr(loaded.policy.actor_critic, name).optimizer.state_dict()["state"]
        assert saved.keys() == restored.keys() and len(saved) > 0
        th.testing.assert_close(restored[0]["exp_avg"], saved[0]["exp_avg"])
    assert loaded._sac.ent_coef_optimizer.state_dict()["state"][0]["step"] == 20
    loaded.set_logger(Logger(folder=None, output_formats=[]))
    fill(loaded, TRANSITIONS, copies=4)
    critic = parameters(loaded.policy.actor_critic.critic)
    loaded.train(gradient_steps=2, batch_size=8)
    assert not all(th.equal(p, q) for p, q in zip(critic, loaded.policy.actor_critic.critic.parameters(), strict=True))


def test_td_value_learner_has_no_actor_critic():
    model = make_model()
    assert model.policy.actor_critic is None and model._sac is None
    assert not any("actor_critic" in name or "ent_coef" in name for name in model.policy.state_dict())


@pytest.mark.parametrize("n_envs", [1, 2])
def test_sac_value_learner_learns_while_collecting(n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = DVPMC(
        "MlpPolicy",
        env,
        value_learner="sac",
        sac_kwargs={"policy_kwargs": {"net_arch": [16]}},
        learning_starts=40,
        model_gradient_steps=5,
        model_train_freq=40,
        population_size=8,
        n_elites=2,
        horizon=3,
        seed=0,
    )
    critic = parameters(model.policy.actor_critic.critic)
    model.learn(80)
    hidden = [layer.out_features for layer in model.policy.actor_critic.actor.latent_pi if isinstance(layer, th.nn.Linear)]
    assert hidden == [16]
    assert model._n_updates > 0 and model._sac._n_updates == model._n_updates
    assert not all(th.equal(p, q) for p, q in zip(critic, model.policy.actor_critic.critic.parameters(), strict=True))
