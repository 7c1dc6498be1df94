# DVPMC hyperparameters, one entry per benchmark env (RL Zoo format).
# Results and the commands that measured them: docs/benchmarks.md.
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e4
  learning_starts: 500
  horizon: 10

Pendulum-v1:
  policy: 'MlpPolicy'
  n_timesteps: !!float 1e4
  learning_starts: 500
  horizon: 10
