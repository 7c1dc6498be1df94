# TD3 entries for our benchmark envs that the RL Zoo lacks (RL Zoo format). For every other env,
# `python -m sb3_dvpmc.train --algo td3` reads the Zoo's own td3.yml (e.g. its tuned Pendulum-v1
# entry, which differs from the SB3 defaults our benchmark ran on Pendulum-v1).
# The entries keep SB3's defaults (no action noise, unlike the Zoo's 'default' entry), as in
# docs/benchmarks.md, so the two commands compare alike.

# Reached mean evaluation return 1000 on 2/5 seeds within 20,000 env steps (at 12,000 and 16,500);
# median final return 259:
# python -m sb3_dvpmc.benchmark --env InvertedPendulum-v5 --algos sac td3 --seeds 5 \
#     --budget 20000 --eval-freq 500 --eval-episodes 5 --threshold 1000 --workers 2 \
#     --out benchmarks/InvertedPendulum-v5-sac-td3-20k
InvertedPendulum-v5:
  policy: 'MlpPolicy'
  n_timesteps: !!float 2e4
