"""Training of the Stable-Baselines3 agents behind ``viscobal train`` (PPO, SAC, residual PPO).

- ``train.hyperparameters``: the rl-baselines3-zoo YAML format, read as rl_zoo3 reads it; the
  shipped files ``train/hyperparams/{ppo,sac}.yml``, keyed by the env ids (both spellings).
- ``train.run``: one run per (algorithm, seed): seeding, the vectorised envs, checkpoints,
  ``--resume``, the run directory and its ``card.json``.
- ``train.callbacks``: the evaluation on fixed seeds (``eval.jsonl`` + TensorBoard) and the
  checkpoint callback.

Trained agents are loaded back by ``agents.loader.load_agent``.
"""
