# SAC entries for our benchmark envs that the RL Zoo lacks (RL Zoo format). For every other env,
# `python -m sb3_dvpmc.train --algo sac` reads the Zoo's own sac.yml (e.g. its tuned Pendulum-v1
# entry, which differs from the SB3 defaults our benchmark ran on Pendulum-v1).
# The entries keep SB3's defaults, as in docs/benchmarks.md, so the two commands compare alike.

# Reached mean evaluation return 1000 at a median 12,500 env steps on 5/5 seeds (range 8,500-18,500):
# python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos sac td3 --seeds 5 \
#     --budget 20000 --eval-freq 500 --eval-episodes 5 --threshold 1000 --workers 2 \
#     --out benchmarks/InvertedPendulum-v5-sac-td3-20k
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 2e4

# SAC + HER with RL Zoo's FetchReach-v1 settings (the Zoo has no v4 entry), observations normalised
# but not rewards: success rate >= 0.95 over 20 deterministic episodes at a median 2,500 env steps
# on 5/5 seeds (range 2,500-3,000), final success rate 1.00 on every seed at 4,000 steps:
# python -m sb3_dvpmc.benchmark --env FetchReach-v4 --algos dvpmc sac --seeds 5 --budget 4000 \
#     --eval-freq 500 --eval-episodes 20 --threshold 0.95 --workers 1 --out benchmarks/FetchReach-v4
FetchReach-v4:
  n_timesteps: !!float 4e3
  policy: 'MultiInputPolicy'
  buffer_size: 1000000
  ent_coef: 'auto'
  batch_size: 256
  gamma: 0.95
  learning_rate: 0.001
  learning_starts: 1000
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(goal_selection_strategy='future', n_sampled_goal=4)"
  policy_kwargs: "dict(net_arch=[64, 64])"
