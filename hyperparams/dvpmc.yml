# DVPMC hyperparameters, one entry per benchmark env (RL Zoo format); the algorithm's defaults
# are the tuned values, so the entries only set the budget. Results and commands: docs/benchmarks.md.

# Reached mean evaluation return 1000 at 1,500 env steps on 5/5 seeds (median 1,500):
# python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos dvpmc sac td3 --seeds 5 \
#     --budget 6000 --eval-freq 500 --eval-episodes 5 --threshold 1000
# CEM with the deterministic model (the defaults) kept after the planner x model runs (2 seeds, steps to
# 1000): MPPI and iCEM tie at a median 1,500, the ensembles take 1,750-2,250 (MPPI's 1/2 seeds), the
# policy prior 2,500 (command: docs/benchmarks.md, "InvertedPendulum-v5: steps to return 1000"):
# python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos dvpmc-cem-det dvpmc-mppi-det ... --seeds 2 \
#     --budget 3000 --threshold 1000 --stop-at-threshold --out benchmarks/InvertedPendulum-v5-planners-models
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 6e3
  learning_starts: 500
  horizon: 10

# Reached mean evaluation return -200 at a median 1,000 env steps on 3/3 seeds:
# python -m sb3_dvpmc.benchmark --env Pendulum-v1 --algos dvpmc sac td3 --seeds 3 \
#     --budget 8000 --eval-freq 500 --eval-episodes 5 --threshold -200
Pendulum-v1:
  policy: 'MlpPolicy'
  n_timesteps: !!float 8e3
  learning_starts: 500
  horizon: 10

# DVPMC's defaults (CEM, deterministic model). Median of 2 seeds, 5 deterministic episodes: 4,439 at 50k
# (SAC 3,190: x1.39) and 5,678 at 100k (SAC 4,389: x1.29); at 10k (seed 0) CEM 1,354 against MPPI 369 and
# iCEM 496; the ensemble with CEM 2,391 at 10k (1 seed, 100k not measured);
# docs/benchmarks.md, "HalfCheetah-v5, 100k env steps":
# python -m sb3_dvpmc.benchmark --env HalfCheetah-v5 --algos dvpmc-cem-det sac td3 --seeds 2 --budget 100000 \
#     --eval-freq 10000 --eval-episodes 5 --workers 1 --ratio-to sac --out benchmarks/HalfCheetah-v5-100k
HalfCheetah-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e5

# Goal-based (sparse reward) with SB3's HerReplayBuffer, gamma 0.95 as in RL Zoo's HER settings.
# Success rate >= 0.95 over 20 deterministic episodes at 1,000 env steps on 5/5 seeds (median 1,000;
# SAC + HER with RL Zoo's settings: 2,500); final success rate at 4,000 steps median 1.00 [0.95-1.00]
# (with DVPMC's default gamma 0.99: also 1,000 steps, but final median 0.90 [0.80-1.00]):
# python -m sb3_dvpmc.benchmark --env FetchReach-v4 --algos dvpmc --seeds 5 --budget 4000 \
#     --eval-freq 500 --eval-episodes 20 --threshold 0.95 --workers 1 --algo-kwargs '{"dvpmc": {"gamma": 0.95}}'
FetchReach-v4:
  policy: 'MultiInputPolicy'
  n_timesteps: !!float 4e3
  learning_starts: 500
  horizon: 10
  gamma: 0.95
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"

# Goal-based, pushing a block: success rate over 20 deterministic episodes at 50k / 200k env steps:
# seed 0 0.20 / 0.90, seed 1 0.05 at 50k, 0.80 at 100k (stopped at 110k); SAC + HER (FetchReach settings)
# 0.05 / 0.05 on both seeds (docs/benchmarks.md, "FetchPush-v4, 200k env steps"):
# python -m sb3_dvpmc.benchmark --env FetchPush-v4 --algos dvpmc --seeds 2 --budget 200000 \
#     --eval-freq 10000 --eval-episodes 20 --threshold 0.95 --workers 1 --algo-kwargs '{"dvpmc": {"gamma": 0.95}}' \
#     --out benchmarks/FetchPush-v4
FetchPush-v4:
  policy: 'MultiInputPolicy'
  n_timesteps: !!float 2e5
  gamma: 0.95
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"
