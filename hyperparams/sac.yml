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
