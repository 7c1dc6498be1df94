# MPCMFRL hyperparameters, one entry per benchmark env (RL Zoo format). The base learner is
# sb3-contrib TRPO with RL Zoo's MuJoCo settings (rl_zoo3/hyperparams/trpo.yml: normalised
# observations and rewards, 2 envs, n_steps 1024, batch 128, 20 critic updates, cg_max_steps 25);
# the lookahead uses MPCMFRL's defaults (H 5, N 128, E 8). These are the settings of
# `python -m sb3_dvpmc.benchmark --algos mpcmfrl`; results and commands: docs/benchmarks.md.

Reacher-v5: &trpo-mujoco
  normalize: true
  n_envs: 2
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  base_algo: 'trpo'
  batch_size: 128
  n_steps: 1024
  gamma: 0.99
  gae_lambda: 0.95
  sub_sampling_factor: 1
  cg_max_steps: 25
  cg_damping: 0.1
  n_critic_updates: 20
  learning_rate: !!float 1e-3
  horizon: 5

Swimmer-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 3e5
  gamma: 0.9999

HalfCheetah-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 5e5
  target_kl: 0.04
