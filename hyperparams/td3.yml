# TD3 entries for the benchmark envs the RL Zoo lacks (RL Zoo format). `python -m sb3_dvpmc.train --algo td3` reads the
# Zoo's own td3.yml for every other env; `python -m sb3_dvpmc.benchmark` uses SB3's defaults there.

# SB3's defaults (no action noise, unlike the Zoo's 'default' entry), the reference run to 20k steps.
# docs/benchmarks.md, "Reference: SAC and TD3 to 20,000 steps"
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 2e4
