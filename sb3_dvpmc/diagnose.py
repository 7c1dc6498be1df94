"""
Model diagnostic: where does a trained agent's predictive model go wrong?

Example::

    python -m sb3_dvpmc.diagnose --algo dvpmc --env InvertedPendulum-v5 -f logs/ --horizon 10

Loads a trained agent from the RL Zoo's log folder (the layout of ``python -m sb3_dvpmc.train``),
runs one real episode with it (deterministic actions) and, from every state of that trajectory,
rolls the learned predictive model open loop through the actions that were really taken, for
``--horizon`` steps: :math:`\\hat s_{t,0} = s_t`, :math:`\\hat s_{t,k} = \\hat f(\\hat s_{t,k-1}, u_{t+k-1})`,
the imagination the planner scores (one :class:`~sb3_dvpmc.common.rollout.ImaginedRollout`). The PNG shows, per state
dimension, the real trajectory with the open-loop predictions started every ``--stride`` steps,
and the prediction error against the number of steps predicted ahead: the RMSE over all start
states of :math:`\\hat s_{t,k} - s_{t+k}`, in units of that dimension's standard deviation along
the trajectory.
"""

import argparse
import os
from typing import Any

import numpy as np
import torch as th


def predictive_model(model: Any) -> Any:
    """
    The policy of a trained agent that holds a learned dynamics model and its model frame.

    :param model: A trained algorithm whose policy has a :class:`~sb3_dvpmc.common.models.DynamicsModel`
        as ``dynamics`` and a :class:`~sb3_dvpmc.common.frame.ModelFrame` as ``frame`` (DVPMC, MPCMFRL);
        an ensemble is diagnosed through its deterministic prediction, the mean over its members of
        their predicted means.
    :raises ValueError: If the agent has none.
    """
    from sb3_dvpmc.common.frame import ModelFrame
    from sb3_dvpmc.common.models import DynamicsModel

    policy = getattr(model, "policy", None)
    has_model = isinstance(getattr(policy, "dynamics", None), DynamicsModel)
    if not has_model or not isinstance(getattr(policy, "frame", None), ModelFrame):
        raise ValueError(
            f"{type(model).__name__} has no learned dynamics model to diagnose; supported: agents whose policy has a "
            "DynamicsModel as `dynamics` and a ModelFrame as `frame` (DVPMC, MPCMFRL)."
        )
    return policy


def real_episode(model: Any, env: Any, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """
    One real episode of the agent, cut at ``n_steps``, in the frame of its models.

    :param model: The trained agent.
    :param env: A VecEnv with one env.
    :param n_steps: Maximum number of steps.
    :return: States ``(T + 1, obs_dim)`` in the model frame and actions scaled to ``[-1, 1]`` ``(T, action_dim)``.
    """
    obs = env.reset()
    states, actions = [obs[0].copy()], []
    state, episode_start = None, np.ones((1,), dtype=bool)
    for _ in range(n_steps):
        action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        # The models take actions scaled to [-1, 1], as stored in SB3's replay buffer.
        actions.append(model.policy.scale_action(action)[0].copy())
        obs, _, dones, infos = env.step(action)
        episode_start = dones
        if dones[0]:
            states.append(np.asarray(infos[0]["terminal_observation"]).copy())
            break
        states.append(obs[0].copy())
    # The env returns observations as the policy sees them (after any VecNormalize).
    model_states = model.policy.frame.to_model_obs(np.asarray(states, dtype=np.float32))
    return np.asarray(model_states, dtype=np.float32), np.asarray(actions, dtype=np.float32)


def open_loop_predictions(policy: Any, states: np.ndarray, actions: np.ndarray, horizon: int) -> np.ndarray:
    """
    Open-loop predictions of the model from every start state that has ``horizon`` real steps after
    it: the imagined rollout of the real actions, through the model's deterministic prediction.

    :param policy: The agent's policy (see :func:`predictive_model`).
    :param states: Real states ``(T + 1, obs_dim)`` in the model frame.
    :param actions: Real scaled actions ``(T, action_dim)``.
    :param horizon: Steps predicted ahead, at least 1.
    :return: ``(T - horizon + 1, horizon, obs_dim)``: entry ``[t, k - 1]`` predicts ``states[t + k]``.
    """
    from sb3_dvpmc.common.rollout import ImaginedRollout

    n_starts = len(actions) - horizon + 1
    if horizon < 1 or n_starts < 1:
        raise ValueError(
            f"The trajectory has {len(actions)} steps, too short for horizon={horizon}: "
            "the horizon must be between 1 and the trajectory length (the episode ended early; lower --horizon)."
        )
    device = policy.frame.action_low.device
    starts = np.arange(n_starts)
    windows = np.stack([actions[starts + k] for k in range(horizon)], axis=1)  # (n_starts, horizon, action_dim)
    with th.no_grad():
        imagined = ImaginedRollout(policy.dynamics, None, None, None, "reward_value", 1.0)(
            th.as_tensor(states[starts], device=device),
            actions=th.as_tensor(windows, device=device).unsqueeze(1),
            score=False,
            particles=False,
            keep_states=True,
        )
    assert imagined.states is not None
    return imagined.states[:, 0, 1:].cpu().numpy()


def horizon_errors(states: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """
    RMSE of the predictions ``k`` steps ahead, per state dimension, in units of the dimension's
    standard deviation along the real trajectory.

    :param states: Real states ``(T + 1, obs_dim)``.
    :param predictions: Output of :func:`open_loop_predictions`.
    :return: ``(horizon, obs_dim)``: row ``k - 1`` is the error ``k`` steps ahead.
    """
    n_starts, horizon, _ = predictions.shape
    targets = np.stack([states[k + 1 : k + 1 + n_starts] for k in range(horizon)], axis=1)
    rmse = np.sqrt(np.mean((predictions - targets) ** 2, axis=0))
    # Constant dimensions would divide by zero: their error stays in state units.
    scale = states.std(axis=0)
    return rmse / np.where(scale > 1e-8, scale, 1.0)


def plot_diagnostic(
    states: np.ndarray, predictions: np.ndarray, errors: np.ndarray, stride: int, title: str, path: str
) -> None:
    """
    Write the diagnostic PNG: one panel per state dimension, then the error against the horizon.

    :param states: Real states ``(T + 1, obs_dim)``.
    :param predictions: Output of :func:`open_loop_predictions`.
    :param errors: Output of :func:`horizon_errors`.
    :param stride: Draw the predictions started every ``stride`` steps.
    :param title: Figure title.
    :param path: Output PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs_dim = states.shape[1]
    horizon = predictions.shape[1]
    n_panels = obs_dim + 1
    n_cols = min(3, n_panels)
    n_rows = -(-n_panels // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.2 * n_cols, 2.8 * n_rows), squeeze=False)
    flat: list[Any] = list(axes.reshape(-1))
    steps = np.arange(len(states))
    for dim in range(obs_dim):
        ax = flat[dim]
        ax.plot(steps, states[:, dim], color="black", lw=1.2, label="real")
        for i, start in enumerate(range(0, len(predictions), stride)):
            ax.plot(
                np.arange(start, start + horizon + 1),
                np.concatenate([states[start : start + 1, dim], predictions[start, :, dim]]),
                color="tab:red",
                lw=1.0,
                alpha=0.8,
                label=f"model, {horizon} steps open loop" if i == 0 else None,
            )
        ax.set_title(f"state dimension {dim}")
        ax.set_xlabel("env step")
        if dim == 0:
            ax.legend(fontsize=7)
    err_ax = flat[obs_dim]
    ahead = np.arange(1, horizon + 1)
    for dim in range(obs_dim):
        err_ax.plot(ahead, errors[:, dim], lw=1.0, alpha=0.7, label=f"dim {dim}")
    err_ax.plot(ahead, errors.mean(axis=1), color="black", lw=2.0, label="mean")
    err_ax.set_title("error vs steps ahead")
    err_ax.set_xlabel("steps predicted ahead")
    err_ax.set_ylabel("RMSE / std of the dimension")
    err_ax.legend(fontsize=6, ncol=2)
    for unused in flat[n_panels:]:
        unused.set_visible(False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def diagnose(
    algo: str,
    env_id: str,
    folder: str,
    horizon: int = 10,
    n_steps: int = 300,
    stride: int | None = None,
    exp_id: int = 0,
    load_best: bool = False,
    load_checkpoint: int | None = None,
    load_last_checkpoint: bool = False,
    seed: int = 0,
    output: str | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """
    Load a trained agent from a Zoo log folder, run one real episode and write the diagnostic PNG.

    :param algo: Zoo name of the algorithm (``dvpmc``, ``mpcmfrl``).
    :param env_id: Gymnasium id of the env.
    :param folder: The Zoo log folder (``-f`` of the train command).
    :param horizon: Steps the model predicts open loop.
    :param n_steps: Maximum length of the real trajectory.
    :param stride: Draw the predictions started every ``stride`` steps (default: ``horizon``).
    :param exp_id: Experiment id (0: the latest run), as in rl_zoo3's enjoy.
    :param load_best: Load ``best_model.zip`` instead of the final model.
    :param load_checkpoint: Load the checkpoint of this many timesteps.
    :param load_last_checkpoint: Load the last checkpoint.
    :param seed: Seed of the env.
    :param output: PNG path (default: ``model_diagnostic_h<horizon>.png`` in the run's folder).
    :param device: Torch device of the loaded agent.
    :return: ``path`` (the PNG), ``errors`` (see :func:`horizon_errors`) and ``n_steps`` (trajectory length).
    """
    import yaml
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import ALGOS, create_test_env, get_model_path, get_saved_hyperparams

    from sb3_dvpmc.zoo import register

    register()
    if algo not in ALGOS:
        raise ValueError(f"Unknown algo {algo!r}; known: {sorted(ALGOS)}")
    env_name = EnvironmentName(env_id)
    _, model_path, log_path = get_model_path(
        exp_id, folder, algo, env_name, load_best, load_checkpoint, load_last_checkpoint  # type: ignore[arg-type]
    )
    # The env as in rl_zoo3's enjoy: saved wrappers, VecNormalize statistics and env kwargs of the run.
    hyperparams, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs = hyperparams.pop("env_kwargs", {}) or {}
    args_path = os.path.join(log_path, env_name, "args.yml")
    if os.path.isfile(args_path):
        with open(args_path) as f:
            loaded_args = yaml.load(f, Loader=yaml.UnsafeLoader)
        env_kwargs = loaded_args.get("env_kwargs") or env_kwargs
    env = create_test_env(
        env_name.gym_id,
        n_envs=1,
        stats_path=stats_path,
        seed=seed,
        should_render=False,
        hyperparams=hyperparams,
        env_kwargs=env_kwargs,
    )
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    # A one-transition replay buffer: the diagnostic needs the models, not the data.
    model = ALGOS[algo].load(model_path, env=env, custom_objects=custom_objects, device=device, buffer_size=1)
    policy = predictive_model(model)
    policy.set_training_mode(False)

    states, actions = real_episode(model, env, n_steps)
    env.close()
    predictions = open_loop_predictions(policy, states, actions, horizon)
    errors = horizon_errors(states, predictions)
    path = output or os.path.join(log_path, f"model_diagnostic_h{horizon}.png")
    title = f"{algo} on {env_id}: {horizon}-step open-loop predictions along {len(actions)} real steps ({model_path})"
    plot_diagnostic(states, predictions, errors, stride or horizon, title, path)
    return {"path": path, "errors": errors, "n_steps": len(actions)}


def main() -> None:
    """Command line of the diagnostic (see the module docstring)."""
    parser = argparse.ArgumentParser(description="Plot a trained agent's open-loop model predictions against a real episode.")
    parser.add_argument("--algo", required=True, help="Zoo name of the algorithm (dvpmc, mpcmfrl)")
    parser.add_argument("--env", required=True, help="environment ID")
    parser.add_argument("-f", "--folder", default="logs", help="Zoo log folder (as -f of the train command)")
    parser.add_argument("--horizon", type=int, default=10, help="steps the model predicts open loop")
    parser.add_argument("-n", "--n-steps", type=int, default=300, help="maximum length of the real trajectory")
    parser.add_argument("--stride", type=int, default=None, help="draw the predictions started every N steps")
    parser.add_argument("--exp-id", type=int, default=0, help="experiment ID (default: 0: latest)")
    parser.add_argument("--load-best", action="store_true", help="load the best model instead of the last one")
    parser.add_argument("--load-checkpoint", type=int, default=None, help="load the checkpoint of this many timesteps")
    parser.add_argument("--load-last-checkpoint", action="store_true", help="load the last checkpoint")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env")
    parser.add_argument("-o", "--output", default=None, help="output PNG (default: in the run's folder)")
    parser.add_argument("--device", default="cpu", help="torch device")
    parser.add_argument("--num-threads", type=int, default=-1, help="torch threads (-1: torch's default)")
    args = parser.parse_args()
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    result = diagnose(
        args.algo,
        args.env,
        args.folder,
        horizon=args.horizon,
        n_steps=args.n_steps,
        stride=args.stride,
        exp_id=args.exp_id,
        load_best=args.load_best,
        load_checkpoint=args.load_checkpoint,
        load_last_checkpoint=args.load_last_checkpoint,
        seed=args.seed,
        output=args.output,
        device=args.device,
    )
    errors = result["errors"]
    print(f"Real trajectory: {result['n_steps']} steps")
    print("RMSE / std per state dimension, 1 step ahead:       " + " ".join(f"{e:.3f}" for e in errors[0]))
    print(f"RMSE / std per state dimension, {len(errors)} steps ahead: " + " ".join(f"{e:.3f}" for e in errors[-1]))
    print(f"Wrote {result['path']}")


if __name__ == "__main__":
    main()
