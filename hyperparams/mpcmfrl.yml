# MPCMFRL hyperparameters, one entry per benchmark env (RL Zoo format). The base learner is
# sb3-contrib TRPO with RL Zoo's MuJoCo settings (rl_zoo3/hyperparams/trpo.yml: normalised
# observations and rewards, 2 envs, n_steps 1024, batch 128, 20 critic updates, cg_max_steps 25);
# the lookahead uses MPCMFRL's defaults (H 5, N 128, E 8). These are the settings of
# `python -m sb3_dvpmc.benchmark --algos mpcmfrl`; results and commands: docs/benchmarks.md.

# At 100k steps, median of 3 seeds over 10 episodes: lookahead -4.4 against MF(D) (the TRPO policy's
# mean action) -6.0 and MF(S) -7.7; with PPO as base_algo -5.8 against -5.9:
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

# At 300k steps, seed 0 only, 10 episodes: lookahead 137.6 against MF(D) 121.4 (x1.13):
# python -m sb3_dvpmc.benchmark --env Swimmer-v5 --algos mpcmfrl --seeds 1 \
#     --budget 300000 --eval-freq 50000 --eval-episodes 10 --save-models
Swimmer-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 3e5
  gamma: 0.9999

# At 500k steps, median of 2 seeds over 10 episodes: lookahead 4,785 against MF(D) 4,304 (x1.11);
# at 100k 2,059 against 1,337 (x1.54):
# python -m sb3_dvpmc.benchmark --env HalfCheetah-v5 --algos mpcmfrl --seeds 2 \
#     --budget 500000 --eval-freq 50000 --eval-episodes 10 --save-models
HalfCheetah-v5:
  <<: *trpo-mujoco
  n_timesteps: !!float 5e5
  target_kl: 0.04
