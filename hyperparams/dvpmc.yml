# DVPMC hyperparameters, one entry per benchmark env (RL Zoo format); the algorithm's defaults
# are the tuned values, so the entries only set the budget. Results and commands: docs/benchmarks.md.

# Reached mean evaluation return 1000 at 1,500 env steps on 5/5 seeds (median 1,500):
# python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos dvpmc sac td3 --seeds 5 \
#     --budget 6000 --eval-freq 500 --eval-episodes 5 --threshold 1000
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
