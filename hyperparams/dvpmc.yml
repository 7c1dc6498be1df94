# DVPMC hyperparameters, one entry per benchmark env (RL Zoo format), read by `python -m sb3_dvpmc.train` and
# `python -m sb3_dvpmc.benchmark`. DVPMC's defaults are its tuned values, so the entries mostly set the budget.

# The 6k-step benchmark against SAC and TD3.
# docs/benchmarks.md, "InvertedPendulum-v5 (threshold: mean evaluation return 1000)"
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 6e3
  learning_starts: 500
  horizon: 10

# The 8k-step benchmark against SAC and TD3.
# docs/benchmarks.md, "Pendulum-v1 (threshold: mean evaluation return -200)"
Pendulum-v1:
  policy: 'MlpPolicy'
  n_timesteps: !!float 8e3
  learning_starts: 500
  horizon: 10

# DVPMC's defaults to 100k steps but the CEM's initial std 0.5 and the 5-step model loss (each ahead on every seed here).
# docs/benchmarks.md, "At 100k env steps: the multi-step model loss on HalfCheetah-v5"
HalfCheetah-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e5
  model_loss_steps: 5
  planner_kwargs:
    init_std: 0.5

# DVPMC's defaults to 100k steps against SAC, the locomotion benchmark's budget.
# docs/benchmarks.md, "Hopper-v5 at 100k env steps"
Hopper-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e5

# DVPMC's defaults to 100k steps against SAC but the 5-step model loss (ahead on all 7 seeds over 50k-100k here).
# docs/benchmarks.md, "At 100k env steps: the multi-step model loss on Walker2d-v5"
Walker2d-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e5
  model_loss_steps: 5

# Sparse goal-based reaching with SB3's HerReplayBuffer and gamma 0.95, as in RL Zoo's HER settings.
# docs/benchmarks.md, "DVPMC + HER with gamma=0.95 (the hyperparams/dvpmc.yml entry)"
FetchReach-v4:
  policy: 'MultiInputPolicy'
  n_timesteps: !!float 4e3
  learning_starts: 500
  horizon: 10
  gamma: 0.95
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"

# Sparse goal-based pushing, the FetchReach-v4 settings.
# docs/benchmarks.md, "FetchPush-v4, 200k env steps: DVPMC + HER against SAC + HER"
FetchPush-v4:
  policy: 'MultiInputPolicy'
  n_timesteps: !!float 2e5
  gamma: 0.95
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"

# Ant without its contact forces, as the MPCMFRL entry; the MPC-Random and MPC-CEM rows set objective and planner.
# docs/benchmarks.md, "Ant-v5, 300k steps"
Ant-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 3e5
  env_kwargs:
    include_cfrc_ext_in_observation: false
