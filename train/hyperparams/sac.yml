# SAC hyperparameters for viscobal, in rl-baselines3-zoo's format (see ppo.yml for the task and
# why the same file serves `viscobal train sac` and `python -m rl_zoo3.train --algo sac`).
# Starting point: the zoo's tuned gSDE SAC entry for PyBullet locomotion
# (HalfCheetahBulletEnv-v0 &pybullet-defaults: lr 7.3e-4, buffer 3e5, batch 256, tau 0.02,
# learning_starts 1e4, use_sde, log_std_init -3, net_arch [400, 300], use_expln). Not tuned on
# this env yet. As in ppo.yml, the time-based settings (gamma, train_freq, learning_starts)
# assume one policy step per 1 ms control step.

VisoElasticBalance-v0: &balance
  # Observations span eight decades: normalise them. Not the reward: it is bounded ([0, 1] per
  # step, -100 on a fall), and running return statistics would drift under the transitions
  # already stored in the replay buffer (the zoo's choice for off-policy entries, e.g.
  # HumanoidBulletEnv-v0).
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  n_envs: 1
  # 1e6 steps = 1000 s of simulated balancing
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_rate: !!float 7.3e-4
  # 3e5 transitions = the last 300 s (50 full episodes); ~65 MB with float32 observations,
  # saved with the checkpoints (the latest one only) so --resume keeps it
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  # 1 s horizon at 1 kHz, as for PPO (ppo.yml)
  gamma: 0.999
  tau: 0.02
  # Collect 64 steps (64 ms), then 16 gradient steps: samples 1 ms apart are nearly
  # duplicates, so one gradient step per 4 env steps loses little and quarters the cost of a
  # 1 kHz task (the zoo's 8/8 is for 8-16 ms steps).
  train_freq: 64
  gradient_steps: 16
  # 1e4 uniformly random steps (~40 falls of ~250 steps each) fill the buffer first.
  learning_starts: 10000
  # gSDE (see ppo.yml): noise smooth in the state rather than 1 kHz white torque noise. With
  # the default sde_sample_freq -1 the noise weights are redrawn at each collection, i.e.
  # every train_freq = 64 steps (64 ms).
  use_sde: true
  policy_kwargs: "dict(log_std_init=-3, net_arch=[400, 300], use_expln=True)"
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalance-v0: *balance
