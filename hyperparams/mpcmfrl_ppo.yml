# MPCMFRL over SB3 PPO (the benchmark's `--algos mpcmfrl_ppo`; with the Zoo: `--algo mpcmfrl -conf hyperparams/mpcmfrl_ppo.yml`),
# RL Zoo's MuJoCo PPO settings: SB3's PPO defaults on 1 env with VecNormalize; the lookahead uses MPCMFRL's defaults.

# The PPO base on every env without its own entry (Reacher-v5 and HalfCheetah-v5 in the benchmarks).
# docs/benchmarks.md, "Reacher-v5, 100k steps, 3 seeds"
default: &ppo-mujoco
  normalize: true
  n_envs: 1
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  base_algo: 'ppo'

# RL Zoo's PPO settings for Swimmer (on 1 env).
# docs/benchmarks.md, "MPCMFRL on MuJoCo: Reacher-v5, Swimmer-v5, HalfCheetah-v5, Ant-v5"
Swimmer-v5:
  <<: *ppo-mujoco
  n_timesteps: !!float 3e5
  gamma: 0.9999
  n_steps: 1024
  batch_size: 256
  learning_rate: !!float 6e-4
  gae_lambda: 0.98
