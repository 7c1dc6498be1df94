r"""The data-source study: how good a dynamics model gets from an MFRL policy's data against
Random+MPC data, and what that means for MPC-MFRL's return.

Hong, Pajarinen & Peters, "Model-based Lookahead Reinforcement Learning", 2019,
https://arxiv.org/abs/1908.06012, Sec. 4.4 and Fig. 3: (a) the test error of forward models trained
on the data of each scheme, on a test set half from each; (b) the return of MPC-MFRL when its model
is trained on the data of each scheme. The two schemes are two benchmark rows of one folder, run
with ``--save-datasets`` (and ``--save-models`` for the MPC-MFRL row)::

    python -m sb3_dvpmc.benchmark --env HalfCheetah-v5 --algos mpcmfrl dvpmc-mpc-random --seeds 2 \
        --budget 100000 --eval-freq 20000 --eval-episodes 10 --workers 1 --save-models --save-datasets \
        --algo-kwargs '{"dvpmc-mpc-random": {"objective": "reward", "planner": "random"}}' \
        --out benchmarks/HalfCheetah-v5-data-source
    python -m sb3_dvpmc.benchmark.data_source --env HalfCheetah-v5 --seeds 2 \
        --checkpoints 20000 40000 60000 80000 100000 --out benchmarks/HalfCheetah-v5-data-source

*Policy* is the data MPC-MFRL's base learner collected (row ``mpcmfrl``); *Random+MPC* the data of
MPC-Random, uniform random actions and then on-policy aggregation of its own MPC actions (row
``dvpmc-mpc-random``). So that the data are the only difference, every model here is fitted afresh
with one protocol: a dynamics and a reward model with MPC-MFRL's architecture, re-initialised and
fitted with ``--gradient-steps`` Adam steps on the first ``k`` transitions a scheme collected
(``k`` = the checkpoint).

* **Test error** (Fig. 3a): on ``--test-size`` transitions of each scheme from the *other* seeds'
  runs (never trained on), the squared error of the predicted next observation per dimension, in
  units of that dimension's variance of state differences on the test set, averaged (1: no better
  than predicting the mean difference).
* **Return** (Fig. 3b): the saved MPC-MFRL agent of the same seed at step ``k``, its models
  replaced by the same freshly fitted ones of each scheme, on ``--eval-episodes`` deterministic
  episodes (the evaluation envs and ``VecNormalize`` statistics of the benchmark).

Writes ``data_source.csv``, ``data_source.md`` (medians over seeds) and ``data_source.png``.
"""

import argparse
import csv
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_dvpmc.benchmark.protocol import check_saved_agent, dataset_path, evaluate, load_saved_agent
from sb3_dvpmc.common.model_fitting import fit_transition_models
from sb3_dvpmc.common.models import DynamicsModel, PredictiveModel, RewardModel

#: The two data sources of the study and the benchmark rows whose datasets they are, by default.
SCHEMES = {"policy": "mpcmfrl", "random_mpc": "dvpmc-mpc-random"}


def load_dataset(path: str) -> dict[str, np.ndarray]:
    """A dataset saved by the benchmark's ``--save-datasets`` (:func:`~sb3_dvpmc.benchmark.protocol.save_dataset`).

    :param path: The ``.npz`` file.
    :raises ValueError: Naming the missing file and the command that writes it.
    """
    if not os.path.exists(path):
        raise ValueError(f"No dataset {path}: run the benchmark for that row and seed with --save-datasets first.")
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def first(data: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The first ``n`` transitions of a dataset (what its agent had after ``n`` env steps).

    :raises ValueError: If it holds fewer.
    """
    size = len(data["obs"])
    if size < n:
        raise ValueError(f"The dataset holds {size} transitions, fewer than the checkpoint {n}.")
    return {key: value[:n] for key, value in data.items()}


def held_out(datasets: Sequence[dict[str, np.ndarray]], size: int, seed: int) -> dict[str, np.ndarray]:
    """``size`` transitions drawn uniformly without replacement from each dataset, concatenated.

    :param datasets: One dataset per scheme.
    :param size: Transitions per dataset.
    :param seed: Seed of the draw.
    """
    rng = np.random.default_rng(seed)
    parts = []
    for data in datasets:
        idx = rng.choice(len(data["obs"]), size=min(size, len(data["obs"])), replace=False)
        parts.append({key: value[idx] for key, value in data.items()})
    return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}


def refit(
    dynamics: DynamicsModel, reward_model: RewardModel, data: dict[str, np.ndarray], gradient_steps: int, seed: int
) -> None:
    """Re-initialise ``dynamics`` and ``reward_model`` and fit them on ``data`` alone (model frame: raw
    observations and rewards, actions in [-1, 1]), with Adam at MPC-MFRL's learning rate.

    :param dynamics: The dynamics model.
    :param reward_model: The reward model.
    :param data: The transitions.
    :param gradient_steps: Adam steps, minibatches of 256.
    :param seed: Seed of the initialisation and the minibatches.
    """
    if not isinstance(dynamics, PredictiveModel):
        raise ValueError(
            f"The data-source study re-initialises deterministic dynamics models only, not {type(dynamics).__name__}."
        )
    th.manual_seed(seed)
    for module in (*dynamics.modules(), *reward_model.modules()):
        if isinstance(module, nn.Linear):
            module.reset_parameters()
    optimizer = th.optim.Adam([*dynamics.parameters(), *reward_model.parameters()], lr=1e-3)
    fit_transition_models(dynamics, reward_model, optimizer, data, gradient_steps, batch_size=256, validation_fraction=0.0)


def model_error(dynamics: DynamicsModel, test: dict[str, np.ndarray]) -> float:
    """Mean squared error of the predicted next observations, per dimension in units of the test set's
    variance of state differences (1: as good as predicting the mean difference everywhere).

    :param dynamics: A fitted dynamics model.
    :param test: The test transitions.
    """
    obs, next_obs = th.as_tensor(test["obs"]), th.as_tensor(test["next_obs"])
    with th.no_grad():
        predicted = dynamics(obs, th.as_tensor(test["actions"]))
    variance = th.var(next_obs - obs, dim=0).clamp_min(1e-8)
    return float(th.mean((predicted - next_obs) ** 2 / variance))


def fresh_models(obs_dim: int, action_dim: int, net_arch: list[int]) -> tuple[PredictiveModel, RewardModel]:
    """A deterministic dynamics model and a reward model with MPC-MFRL's default layers."""
    return PredictiveModel(obs_dim, action_dim, net_arch), RewardModel(obs_dim, action_dim, net_arch)


def evaluate_with_models(
    out_dir: str,
    env_id: str,
    row: str,
    seed: int,
    step: int,
    dynamics: DynamicsModel,
    reward_model: RewardModel,
    episodes: int,
) -> float:
    """The mean return of the saved MPC-MFRL agent of ``row`` at ``step`` acting with ``dynamics`` and
    ``reward_model`` (fitted by :func:`refit`) in place of its own models.

    :raises ValueError: If the agent was not saved (``--save-models``) or its models have other layers.
    """
    agent, eval_env = load_saved_agent(out_dir, env_id, row, seed, step, episodes)
    try:
        agent.policy.dynamics.load_state_dict(dynamics.state_dict())
        agent.policy.reward_model.load_state_dict(reward_model.state_dict())
    except RuntimeError as error:
        eval_env.close()
        raise ValueError(f"The agent of {row!r} has other model layers than the study's net_arch: {error}") from error
    returns, _ = evaluate(agent, eval_env, episodes)
    eval_env.close()
    return float(np.mean(returns))


def study(
    out_dir: str,
    env_id: str,
    seeds: int,
    checkpoints: Sequence[int],
    gradient_steps: int = 5000,
    test_size: int = 5000,
    eval_episodes: int = 10,
    returns: bool = True,
    schemes: dict[str, str] | None = None,
    net_arch: Sequence[int] = (200, 200),
) -> list[dict[str, Any]]:
    """Run the study on a benchmark folder (see the module docstring) and write its files.

    :param out_dir: The benchmark folder with the rows' datasets (and the MPC-MFRL agents).
    :param env_id: Gymnasium id.
    :param seeds: Seeds ``0 .. seeds - 1`` of both rows; at least 2 (the test set of a seed comes from the others).
    :param checkpoints: Env steps ``k`` at which models are fitted on the first ``k`` transitions.
    :param gradient_steps: Adam steps of each fit.
    :param test_size: Test transitions per scheme and seed.
    :param eval_episodes: Episodes per return evaluation.
    :param returns: Also evaluate MPC-MFRL with each scheme's models (Fig. 3b).
    :param schemes: Scheme name to row (default :data:`SCHEMES`); the first is the MPC-MFRL row.
    :param net_arch: Hidden layers of the fitted models.
    :return: One result per (scheme, seed, checkpoint).
    :raises ValueError: For fewer than 2 seeds or a missing dataset or agent, before any fitting.
    """
    schemes = dict(schemes or SCHEMES)
    if seeds < 2:
        raise ValueError(
            f"The data-source study needs at least 2 seeds (the test set of a seed comes from the others), got {seeds}."
        )
    if not checkpoints or min(checkpoints) < 1:
        raise ValueError(f"Checkpoints must be env steps >= 1, got {list(checkpoints)}.")
    data = {(name, s): load_dataset(dataset_path(out_dir, row, s)) for name, row in schemes.items() for s in range(seeds)}
    for dataset in data.values():
        first(dataset, max(checkpoints))  # refuses a short dataset now, not after hours of fitting
    policy_row = next(iter(schemes.values()))
    if returns:
        for s in range(seeds):
            for step in checkpoints:
                check_saved_agent(out_dir, policy_row, s, step)
    results: list[dict[str, Any]] = []
    for s in range(seeds):
        others = [o for o in range(seeds) if o != s]
        halves = {name: held_out([data[(name, o)] for o in others], test_size // len(others), seed=s) for name in schemes}
        test = {key: np.concatenate([half[key] for half in halves.values()]) for key in halves[next(iter(schemes))]}
        obs_dim, action_dim = test["obs"].shape[1], test["actions"].shape[1]
        for name in schemes:
            for step in checkpoints:
                train = first(data[(name, s)], step)
                dynamics, reward_model = fresh_models(obs_dim, action_dim, list(net_arch))
                refit(dynamics, reward_model, train, gradient_steps, s)
                result: dict[str, Any] = {
                    "scheme": name,
                    "seed": s,
                    "timesteps": step,
                    "test_error": model_error(dynamics, test),
                }
                for half_name, half in halves.items():
                    result[f"test_error_on_{half_name}"] = model_error(dynamics, half)
                result["mean_return"] = (
                    evaluate_with_models(out_dir, env_id, policy_row, s, step, dynamics, reward_model, eval_episodes)
                    if returns
                    else float("nan")
                )
                results.append(result)
                print(result, flush=True)
    write(out_dir, env_id, results, schemes)
    return results


def write(out_dir: str, env_id: str, results: list[dict[str, Any]], schemes: dict[str, str]) -> None:
    """``data_source.csv``, ``data_source.md`` and ``data_source.png`` from the study's results."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(os.path.join(out_dir, "data_source.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(results[0]))
        writer.writeheader()
        writer.writerows(results)
    steps = sorted({r["timesteps"] for r in results})
    n_seeds = len({r["seed"] for r in results})

    def median(name: str, step: int, key: str) -> float:
        return float(np.median([r[key] for r in results if r["scheme"] == name and r["timesteps"] == step]))

    lines = [
        f"Medians over {n_seeds} seeds. Test error: squared error per dimension in units of the test set's "
        "variance of state differences.",
        "",
        "| scheme (row) | metric | " + " | ".join(f"{s:,}" for s in steps) + " |",
        "|---|---|" + "---|" * len(steps),
    ]
    for name, row in schemes.items():
        for key in ("test_error", *(f"test_error_on_{h}" for h in schemes), "mean_return"):
            cells = [median(name, s, key) for s in steps]
            fmt = "{:.1f}" if key == "mean_return" else "{:.3f}"
            lines.append(f"| {name} ({row}) | {key} | " + " | ".join(fmt.format(c) for c in cells) + " |")
    with open(os.path.join(out_dir, "data_source.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    fig, (ax_error, ax_return) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name in schemes:
        ax_error.plot(steps, [median(name, s, "test_error") for s in steps], marker="o", label=name)
        ax_return.plot(steps, [median(name, s, "mean_return") for s in steps], marker="o", label=f"MPC-MFRL ({name})")
    ax_error.set_title(f"{env_id}: (a) test error of the dynamics model", fontsize=10)
    ax_error.set_ylabel("squared error / variance of state differences")
    ax_error.set_yscale("log")
    ax_return.set_title(f"(b) MPC-MFRL with each scheme's model (median of {n_seeds} seeds)", fontsize=10)
    ax_return.set_ylabel("mean evaluation return")
    for ax in (ax_error, ax_return):
        ax.set_xlabel("environment steps (transitions the model is fitted on)")
        ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "data_source.png"), dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    """The study's command (see the module docstring).

    :param argv: The arguments (``None``: ``sys.argv``).
    """
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", required=True)
    parser.add_argument("--out", required=True, help="the benchmark folder holding both rows' datasets")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--checkpoints", type=int, nargs="+", required=True)
    parser.add_argument("--gradient-steps", type=int, default=5000)
    parser.add_argument("--test-size", type=int, default=5000, help="test transitions per scheme")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--no-returns", action="store_true", help="test errors only (no MPC-MFRL agents needed)")
    parser.add_argument("--policy-row", default=SCHEMES["policy"])
    parser.add_argument("--mpc-row", default=SCHEMES["random_mpc"])
    args = parser.parse_args(argv)
    if min(args.gradient_steps, args.test_size, args.eval_episodes) < 1:
        parser.error("--gradient-steps, --test-size and --eval-episodes must be >= 1")
    th.set_num_threads(1)
    try:
        study(
            args.out,
            args.env,
            args.seeds,
            args.checkpoints,
            args.gradient_steps,
            args.test_size,
            args.eval_episodes,
            returns=not args.no_returns,
            schemes={"policy": args.policy_row, "random_mpc": args.mpc_row},
        )
    except ValueError as error:
        parser.error(str(error))
    with open(os.path.join(args.out, "data_source.md")) as f:
        print(f.read())


if __name__ == "__main__":
    main()
