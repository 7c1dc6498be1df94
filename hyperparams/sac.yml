# SAC entries for the benchmark envs the RL Zoo lacks (RL Zoo format). `python -m sb3_dvpmc.train --algo sac` reads the
# Zoo's own sac.yml for every other env; `python -m sb3_dvpmc.benchmark` uses SB3's defaults there.

# SB3's defaults, the reference run to 20k steps.
# docs/benchmarks.md, "Reference: SAC and TD3 to 20,000 steps"
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 2e4

# SAC + HER with RL Zoo's FetchReach-v1 settings (the Zoo has no v4 entry), observations normalised but not rewards.
# docs/benchmarks.md, "FetchReach-v4, goal-based, HER (threshold: success rate 0.95)"
FetchReach-v4: &her-fetch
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

# The FetchReach-v4 settings: the Zoo has no SAC entry for FetchPush, and its TQC entry does not fit the budget.
# docs/benchmarks.md, "FetchPush-v4, 200k env steps: DVPMC + HER against SAC + HER"
FetchPush-v4:
  <<: *her-fetch
  n_timesteps: !!float 2e5
