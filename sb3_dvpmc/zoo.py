"""
RL Zoo integration: our algorithms next to the Zoo's, our hyperparameter files, our Optuna samplers.

This is the one registry of the package's command-line algorithms. :func:`register` adds every entry
of :data:`ZOO_ALGORITHMS` to rl_zoo3's own tables (``rl_zoo3.utils.ALGOS``,
``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``), the way the Zoo's
``train_sbx.py`` adds SBX, so that rl_zoo3's ``train``, ``enjoy`` and ``record_video`` accept them.
:class:`ExperimentManager` is the Zoo's own, with two changes: the default hyperparameter file of an
algorithm is ours (:func:`default_hyperparams_file`), and an entry with a key no one accepts fails
with the key and the file named (:func:`check_hyperparams_keys`).

Adding an algorithm is one :class:`ZooAlgorithm` in :func:`_algorithms` plus ``hyperparams/<name>.yml``.
"""

import argparse
import copy
import inspect
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.utils
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

import sb3_dvpmc

#: Our hyperparameter files: ``sb3_dvpmc/hyperparams`` is a link to the top-level ``hyperparams/``
#: (the single source), shipped as package data (the layout rl_zoo3 itself uses).
HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"

#: Keys of a Zoo hyperparameter entry that the ExperimentManager consumes itself (not constructor arguments).
ZOO_KEYS = frozenset(
    {
        "n_timesteps",
        "n_envs",
        "normalize",
        "monitor_kwargs",
        "env_kwargs",
        "frame_stack",
        "env_wrapper",
        "vec_env_wrapper",
        "callback",
        "noise_type",
        "noise_std",
    }
)
#: Constructor arguments the ExperimentManager sets from the command line; an entry must not repeat them.
COMMAND_LINE_KEYS = {"env": "--env", "seed": "--seed", "verbose": "--verbose", "device": "--device", "tensorboard_log": "-tb"}

Sampler = Callable[[optuna.Trial, int, int, dict[str, Any]], dict[str, Any]]
Converter = Callable[[dict[str, Any]], dict[str, Any]]


@dataclass(frozen=True)
class ZooAlgorithm:
    """
    One command-line algorithm.

    :param algo_class: The SB3 algorithm class.
    :param sampler: Optuna sampler with rl_zoo3's signature ``(trial, n_actions, n_envs, additional_args)``.
    :param converter: Maps the raw parameters of a trial (``trial.params``) to constructor hyperparameters;
        the Zoo uses it to train with a trial of a stored study (``--trial-id``).
    :param forwarded_keys: For a class whose constructor takes ``**kwargs``: the extra keys it accepts,
        given the entry (e.g. the constructor arguments of its base learner). ``None``: no ``**kwargs``.
    """

    algo_class: type[BaseAlgorithm]
    sampler: Sampler
    converter: Converter
    forwarded_keys: Callable[[dict[str, Any]], set[str]] | None = None


# ----------------------------------------------------------------------------- Optuna samplers
def convert_dvpmc_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    DVPMC hyperparameters from the raw parameters of a trial (see :func:`sample_dvpmc_params`).

    :param sampled_params: ``trial.params`` of a DVPMC study.
    :return: Keyword arguments of :class:`~sb3_dvpmc.DVPMC`.
    """
    params = dict(sampled_params)
    params["gamma"] = 1.0 - params.pop("one_minus_gamma")
    params["population_size"] = 2 ** params.pop("population_size_pow")
    # Elites as a fraction keeps n_elites <= population_size whatever the population is.
    params["n_elites"] = max(1, round(params.pop("elite_fraction") * params["population_size"]))
    spread = params.pop("init_std")
    if params.get("planner") == "mppi":
        # MPPI has no elites; its sampling spread is noise_std, its weighting a temperature.
        params["planner_kwargs"] = {"noise_std": spread, "temperature": params.pop("temperature")}
    else:
        params["planner_kwargs"] = {"init_std": spread}
    return params


def sample_dvpmc_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """
    Optuna sampler of DVPMC hyperparameters: the planner (CEM, MPPI or iCEM; horizon, population,
    elites, iterations, initial spread, MPPI's temperature; the share of proposals from the policy
    prior), the value learning (learning rate, tau, TD steps, gamma) and the
    model fitting (learning rate, schedule). Network sizes are left to the entry (``policy_kwargs``).

    :param trial: The Optuna trial.
    :param n_actions: Size of the action (unused: CEM works in the scaled action space).
    :param n_envs: Number of envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused).
    :return: Keyword arguments of :class:`~sb3_dvpmc.DVPMC`.
    """
    sampled = {
        "planner": trial.suggest_categorical("planner", ["cem", "mppi", "icem"]),
        "prior_fraction": trial.suggest_categorical("prior_fraction", [0.0, 0.1, 0.25]),
        "horizon": trial.suggest_int("horizon", 3, 20),
        "population_size_pow": trial.suggest_int("population_size_pow", 6, 9),
        "elite_fraction": trial.suggest_float("elite_fraction", 0.05, 0.2),
        "n_iterations": trial.suggest_int("n_iterations", 1, 4),
        "init_std": trial.suggest_float("init_std", 0.1, 1.0, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),
        "tau": trial.suggest_float("tau", 0.005, 0.1, log=True),
        "gradient_steps": trial.suggest_int("gradient_steps", 1, 4),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.003, 0.05, log=True),
        "model_learning_rate": trial.suggest_float("model_learning_rate", 1e-4, 3e-3, log=True),
        "model_train_freq": trial.suggest_categorical("model_train_freq", [100, 250, 500]),
        "model_gradient_steps": trial.suggest_categorical("model_gradient_steps", [100, 250, 500]),
    }
    if sampled["planner"] == "mppi":
        sampled["temperature"] = trial.suggest_float("temperature", 0.1, 10.0, log=True)
    hyperparams = convert_dvpmc_params(sampled)
    # Stored with the trial so the derived values are visible in the study, as the Zoo does for gamma.
    for key in ("gamma", "population_size", "n_elites"):
        trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def convert_mpcmfrl_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    MPCMFRL hyperparameters from the raw parameters of a trial (see :func:`sample_mpcmfrl_params`).

    :param sampled_params: ``trial.params`` of an MPCMFRL study.
    :return: Keyword arguments of ``MPCMFRL`` (the base learner's ones are forwarded by it).
    """
    params = dict(sampled_params)
    params["gamma"] = 1.0 - params.pop("one_minus_gamma")
    params["gae_lambda"] = 1.0 - params.pop("one_minus_gae_lambda")
    params["n_samples"] = 2 ** params.pop("n_samples_pow")
    params["n_elites"] = max(1, round(params.pop("elite_fraction") * params["n_samples"]))
    params["n_steps"] = 2 ** params.pop("n_steps_pow")
    return params


def sample_mpcmfrl_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """
    Optuna sampler of MPCMFRL hyperparameters: the planner (horizon, samples, elites) and the base
    on-policy learner (rollout length, learning rate, discount and GAE factors).

    :param trial: The Optuna trial.
    :param n_actions: Size of the action (unused).
    :param n_envs: Number of envs (unused).
    :param additional_args: rl_zoo3's extra arguments (unused).
    :return: Keyword arguments of ``MPCMFRL``.
    """
    sampled = {
        "horizon": trial.suggest_int("horizon", 2, 10),
        "n_samples_pow": trial.suggest_int("n_samples_pow", 5, 9),
        "elite_fraction": trial.suggest_float("elite_fraction", 0.05, 0.3),
        "n_steps_pow": trial.suggest_int("n_steps_pow", 8, 11),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.003, 0.05, log=True),
        "one_minus_gae_lambda": trial.suggest_float("one_minus_gae_lambda", 0.001, 0.1, log=True),
    }
    hyperparams = convert_mpcmfrl_params(sampled)
    for key in ("gamma", "gae_lambda", "n_samples", "n_elites", "n_steps"):
        trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def _mpcmfrl_forwarded_keys(hyperparams: dict[str, Any]) -> set[str]:
    # MPCMFRL forwards its extra keywords to the base on-policy learner's constructor.
    from sb3_contrib import TRPO
    from stable_baselines3 import PPO

    base = hyperparams.get("base_algo", "trpo")
    base_class = {"trpo": TRPO, "ppo": PPO}.get(base) if isinstance(base, str) else base
    if base_class is None:
        return set()  # MPCMFRL itself reports the unknown base_algo
    return set(inspect.signature(base_class).parameters)


def _algorithms() -> dict[str, ZooAlgorithm]:
    algorithms = {"dvpmc": ZooAlgorithm(sb3_dvpmc.DVPMC, sample_dvpmc_params, convert_dvpmc_params)}
    # MPCMFRL joins as soon as the package provides it.
    mpcmfrl = getattr(sb3_dvpmc, "MPCMFRL", None)
    if mpcmfrl is not None:
        algorithms["mpcmfrl"] = ZooAlgorithm(mpcmfrl, sample_mpcmfrl_params, convert_mpcmfrl_params, _mpcmfrl_forwarded_keys)
    return algorithms


#: Our command-line algorithms by Zoo name.
ZOO_ALGORITHMS: dict[str, ZooAlgorithm] = _algorithms()


def register() -> None:
    """Add our algorithms and their Optuna samplers to rl_zoo3's tables (idempotent)."""
    # The Zoo's tables are typed by their first entries; ours have the same signatures.
    samplers: dict[str, Any] = rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER
    converters: dict[str, Any] = rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER
    for name, entry in ZOO_ALGORITHMS.items():
        rl_zoo3.utils.ALGOS[name] = entry.algo_class
        samplers[name] = entry.sampler
        converters[name] = entry.converter
    # The goal-based benchmark envs (FetchReach-v4, ...) without `--gym-packages gymnasium_robotics`.
    try:
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    except ImportError:
        pass


# ----------------------------------------------------------------------------- hyperparameter files
def read_entries(path: Path) -> dict[str, Any]:
    """
    The entries of a hyperparameter file by env id (empty if the file does not exist).

    :param path: The yml file.
    """
    import yaml

    if not path.is_file():
        return {}
    with open(path) as f:
        return yaml.safe_load(f) or {}


def find_entry(path: Path, env_id: str) -> dict[str, Any] | None:
    """
    The entry the Zoo uses for ``env_id``: the env's own, else the file's ``default`` entry, else ``None``.

    :param path: The yml file.
    :param env_id: Gymnasium id of the env.
    """
    entries = read_entries(path)
    entry = entries.get(env_id, entries.get("default"))
    return None if entry is None else dict(entry)


def default_hyperparams_file(algo: str, env_id: str) -> str | None:
    """
    Our hyperparameter file for ``algo`` on ``env_id``, or ``None`` to keep the Zoo's.

    Our algorithms always use ``hyperparams/<algo>.yml`` (so a missing env entry names that file).
    For the Zoo's algorithms our file (``sac.yml``, ``td3.yml``) only adds envs the Zoo lacks: it
    is used when it has an entry for the env, and the Zoo's file otherwise.

    :param algo: Zoo name of the algorithm.
    :param env_id: Gymnasium id of the env.
    """
    path = HYPERPARAMS_DIR / f"{algo}.yml"
    if algo in ZOO_ALGORITHMS:
        return str(path)
    if env_id in read_entries(path):
        return str(path)
    return None


def accepted_keys(algo: str, hyperparams: dict[str, Any]) -> set[str]:
    """
    Keys a Zoo entry of ``algo`` may hold: the constructor arguments of its class (and what a
    ``**kwargs`` constructor forwards) plus the keys the ExperimentManager consumes itself.

    :param algo: Zoo name of the algorithm (ours or the Zoo's).
    :param hyperparams: The entry (some classes accept keys that depend on it, e.g. ``base_algo``).
    """
    algo_class = rl_zoo3.utils.ALGOS[algo]
    parameters = inspect.signature(algo_class).parameters
    keys = set(parameters) - {"_init_setup_model"}
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        entry = ZOO_ALGORITHMS.get(algo)
        if entry is None or entry.forwarded_keys is None:
            return keys | set(hyperparams)  # cannot tell: leave the check to the constructor
        keys |= entry.forwarded_keys(hyperparams)
    return (keys - set(COMMAND_LINE_KEYS)) | ZOO_KEYS


def check_hyperparams_keys(
    algo: str,
    env_id: str,
    hyperparams: dict[str, Any],
    config: str,
    custom_keys: set[str] | None = None,
    custom_flag: str = "-params",
) -> None:
    """
    Refuse a hyperparameter entry with a key that neither the algorithm nor the Zoo accepts.

    :param algo: Zoo name of the algorithm.
    :param env_id: The env whose entry it is.
    :param hyperparams: The entry, after the ``-params`` overrides.
    :param config: The hyperparameter file the entry comes from (named in the error).
    :param custom_keys: Keys given on the command line with ``custom_flag`` (named as such in the error).
    :param custom_flag: The command-line flag that gave ``custom_keys``.
    :raises ValueError: Naming the unknown keys, their origin and the accepted keys.
    """
    custom_keys = custom_keys or set()
    for key in hyperparams:
        if key in COMMAND_LINE_KEYS:
            origin = custom_flag if key in custom_keys else f"the {env_id!r} entry of {config}"
            raise ValueError(
                f"Hyperparameter {key!r} in {origin} is set by the Zoo from the command line: "
                f"use {COMMAND_LINE_KEYS[key]} instead."
            )
    unknown = sorted(set(hyperparams) - accepted_keys(algo, hyperparams))
    if unknown:
        from_params = [key for key in unknown if key in custom_keys]
        from_file = [key for key in unknown if key not in custom_keys]
        origins = []
        if from_file:
            origins.append(f"{from_file} in the {env_id!r} entry of {config}")
        if from_params:
            origins.append(f"{from_params} given with {custom_flag}")
        raise ValueError(
            f"Unknown {algo} hyperparameter(s) {' and '.join(origins)}; accepted keys: "
            f"{sorted(accepted_keys(algo, hyperparams))}"
        )


class ExperimentManager(rl_zoo3.exp_manager.ExperimentManager):
    """
    rl_zoo3's ``ExperimentManager`` (same arguments) that reads our hyperparameter files by default
    (:func:`default_hyperparams_file`) and checks the keys of the entry it reads
    (:func:`check_hyperparams_keys`); everything else is the Zoo's.

    :param args: The parsed command line of ``rl_zoo3.train``.
    :param algo: Zoo name of the algorithm.
    :param env_id: Gymnasium id of the env.
    :param more_args: The other positional arguments of rl_zoo3's ``ExperimentManager``, unchanged.
    :param kwargs: Its keyword arguments, unchanged (``config``: an explicit file, ``-conf``, wins).
    """

    def __init__(self, args: Any, algo: str, env_id: str, *more_args: Any, **kwargs: Any) -> None:
        super().__init__(args, algo, env_id, *more_args, **kwargs)
        if not kwargs.get("config"):
            ours = default_hyperparams_file(algo, self.env_name.gym_id)
            if ours is not None:
                self.config = ours

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.config.endswith((".yml", ".yaml")) and not os.path.isfile(self.config):
            raise ValueError(f"No hyperparameter file for {self.algo}: {self.config} does not exist.")
        hyperparams, saved_hyperparams = super().read_hyperparameters()
        check_hyperparams_keys(self.algo, self.env_name.gym_id, hyperparams, self.config, set(self.custom_hyperparams or {}))
        return hyperparams, saved_hyperparams


def build_model(
    algo: str, env_id: str, hyperparams: dict[str, Any], seed: int, config: str, custom_keys: set[str] | None = None
) -> tuple[BaseAlgorithm, list[BaseCallback]]:
    """
    A model built from a hyperparameter entry as rl_zoo3's ``train`` builds it (the same key translation:
    ``normalize``, ``n_envs``, ``dict(...)`` strings, schedules, action noise, wrappers), without a log folder.
    ``n_timesteps`` is ignored: the caller decides how long to train.

    :param algo: Zoo name of the algorithm.
    :param env_id: Gymnasium id of the env.
    :param hyperparams: The entry, with any overrides already applied (not modified).
    :param seed: Seed of the algorithm and of the training envs.
    :param config: The file the entry comes from (named in errors).
    :param custom_keys: Keys that are overrides, named as coming from ``--algo-kwargs`` in errors.
    :return: The model (verbose 0) and the callbacks that the entry asks for.
    :raises ValueError: For a key that neither the algorithm nor the Zoo accepts.
    """
    register()
    check_hyperparams_keys(algo, env_id, hyperparams, config, custom_keys, custom_flag="--algo-kwargs")
    manager = ExperimentManager(argparse.Namespace(), algo, env_id, "", seed=seed, verbose=0, config=config)
    # The Zoo's own preprocessing mutates the entry (and its nested dicts): give it a copy.
    entry = {"n_timesteps": 0, **copy.deepcopy(hyperparams)}
    kwargs, manager.env_wrapper, callbacks, manager.vec_env_wrapper = manager._preprocess_hyperparams(entry)
    env = manager.create_envs(manager.n_envs, no_log=True)
    kwargs = manager._preprocess_action_noise(kwargs, dict(hyperparams), env)
    return rl_zoo3.utils.ALGOS[algo](env=env, seed=seed, verbose=0, **kwargs), callbacks
