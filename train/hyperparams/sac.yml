# SAC hyperparameters for viscobal, in rl-baselines3-zoo's format (see ppo.yml for the task and
# why the same file serves `viscobal train sac` and `python -m rl_zoo3.train --algo sac`).
# Starting point: the zoo's SAC entries for MuJoCo locomotion (Hopper-v3 and the like:
# learning_starts 1e4, otherwise SB3's defaults: lr 3e-4, batch 256, tau 0.005, one gradient
# step per env step, automatic entropy coefficient). The env's settings are ppo.yml's: joint
# targets about the reset posture every 10 ms, low-passed at 4 Hz, tracked by the 1 kHz joint
# PD, on the same training distribution; the time-based settings are in those 10 ms steps.
# Measured (the shipped agents/trained/sac, 3 seeds x 150k steps, 27-38 min each on shared
# cores): evaluation falls 80-100 % -> 0-10 %, but the CoM drifts (state cost 0.13-0.44 m, past
# the paper's 0.07 m stability bound) and the snap cost is ~5e5 m/s^4: the bounded reward's
# alive term outweighs its position term once the robot stands. Not tuned further.

VisoElasticBalance-v0: &balance
  env_kwargs:
    action_mode: joint_targets
    policy_period: 10
    action_smoothing: lowpass
    smoothing_hz: 4.0
    # the training distribution: see ppo.yml
    noise_probability: 0.5
    filter_with_noise: true
    coulomb_probability: 0.5
    init_com_speed_range: [0.0, 0.2]
    random_direction: true
    push_probability: 0.3
    push_force_range: [20.0, 80.0]
  # Observations span eight decades: normalise them. Not the reward: it is bounded ([0, 10] per
  # 10 ms step, -100 on a fall), and running return statistics would drift under the
  # transitions already stored in the replay buffer (the zoo's choice for off-policy entries,
  # e.g. HumanoidBulletEnv-v0).
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  n_envs: 1
  # 1.5e5 steps of 10 ms = 1500 s of simulated balancing (~250 episodes); SAC's cost is its
  # gradient steps (one per env step, 4-8 ms each on one shared core): ~20 min on this machine
  n_timesteps: !!float 1.5e5
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  # every transition of the run (1.5e5 x 23 float32 observations, ~30 MB)
  buffer_size: 150000
  batch_size: 256
  ent_coef: 'auto'
  # 1 / (1 - gamma) = 100 steps of 10 ms = 1 s, as ppo.yml
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  # 1e4 uniformly random steps (100 s, ~50 episodes that mostly fall) fill the buffer first
  learning_starts: 10000
  # Plain Gaussian noise: held 10 ms and low-passed at 4 Hz, it reaches the joints smoothly
  use_sde: false
  policy_kwargs: "dict(net_arch=[256, 256])"
  # the paper's two costs of each training episode in monitor.csv (last-step info keys)
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalance-v0: *balance
