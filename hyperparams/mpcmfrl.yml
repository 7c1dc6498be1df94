# MPCMFRL hyperparameters, one entry per benchmark env (RL Zoo format). The base learner is
# sb3-contrib TRPO with RL Zoo's MuJoCo settings (rl_zoo3/hyperparams/trpo.yml: normalised
# observations and rewards, 2 envs, n_steps 1024, batch 128, 20 critic updates, cg_max_steps 25);
# the lookahead uses MPCMFRL's defaults (H 5, N 128, E 8). These are the settings of
# `python -m sb3_dvpmc.benchmark --algos mpcmfrl`; results and commands: docs/benchmarks.md.

# Seed 0 at 100k steps: lookahead -4.4 against MF(D) -6.0 (mean of 10 episodes; 3-seed medians in docs/benchmarks.md):
# python -m sb3_dvpmc.benchmark --env Reacher-v5 --algos mpcmfrl mpcmfrl_ppo --seeds 3 \
#     --budget 100000 --eval-freq 10000 --eval-episodes 10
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

# Measured in the run below (results in docs/benchmarks.md); budget 300k steps, 1 seed:
# python -m sb3_dvpmc.benchmark --env Swimmer-v5 --algos mpcmfrl --seeds 1 \
#     --budget 300000 --eval-freq 50000 --eval-episodes 10 --save-models
Swimmer-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 3e5
  gamma: 0.9999

# Seed 0 at 50k steps: lookahead 482 against MF(D) 536; at 100k (separate check, 5 episodes) 1218 against 683:
# python -m sb3_dvpmc.benchmark --env HalfCheetah-v5 --algos mpcmfrl --seeds 1 \
#     --budget 500000 --eval-freq 50000 --eval-episodes 10 --save-models
HalfCheetah-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 5e5
  target_kl: 0.04
