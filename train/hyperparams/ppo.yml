# PPO hyperparameters for viscobal, in rl-baselines3-zoo's format (rl_zoo3 2.9: one entry per
# env id, read by both `viscobal train ppo|residual-ppo` and `python -m rl_zoo3.train --algo ppo
# --gym-packages viscobal_env --conf-file <this file>`, so a zoo run and a viscobal run use the
# same settings).
#
# Starting points: the zoo's tuned gSDE entries for PyBullet locomotion (HalfCheetahBulletEnv-v0
# &pybullet-defaults: lr 3e-5, ReLU, ortho_init False, net_arch 256x256, use_sde) and its
# Hopper-v4 entry (gamma 0.999, normalize). No value here was tuned by a full training run; they
# are reasoned choices, justified below, with a few short measurements on this env (80k-step
# runs, one seed: enough to see PPO's update statistics, not final performance). No
# env_wrapper: the time limit is a truncation, which SB3 bootstraps, so no TimeFeatureWrapper.

# --- from scratch: 4 joint torques every 1 ms (the env's default policy_period = 1) -----------
# Time-based settings (gamma, gae_lambda, n_steps, sde_sample_freq) assume that 1 ms policy
# step; env kwargs that make the policy act less often need them scaled (--params).
VisoElasticBalance-v0: &balance
  # Observations range over ~1e-3 (m) to ~1e5 (N/s): normalise them. Returns reach ~1e3 (a
  # bounded reward in [0, 1] per step over 1000-step horizons, -100 on a fall): normalise
  # them too (VecNormalize gets gamma below, as in the zoo).
  normalize: true
  # 8 envs: one policy forward serves 8 env steps (a forward costs about as much as several
  # env steps), and 8 decorrelated episodes feed each update. DummyVecEnv (viscobal train's
  # default): an env step costs ~35 us, less than SubprocVecEnv's pipe round trip.
  n_envs: 8
  # 5e6 steps = 5000 s of simulated balancing (~830 full episodes), 5x the zoo's 1e6 for
  # Hopper (8 ms steps) because our steps are 8x shorter.
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  # 1024 steps x 8 envs = 8192 samples (8.2 s of simulated time) per update
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  # 1 / (1 - gamma) = 1000 steps = 1 s: the time scale on which a push is recovered or a fall
  # develops on soft ground; 0.99 would see only 0.1 s ahead.
  gamma: 0.999
  # GAE credit window 1 / (1 - gamma lambda) ~ 50 steps = 50 ms
  gae_lambda: 0.98
  # The zoo's gSDE value. Measured here: at 3e-4 (SB3's default) every update had approx_kl
  # 0.5-0.8 and a clip fraction 0.85-0.9; at 3e-5 approx_kl fell to 0.03-0.08 with the same
  # progress over the first 80k steps (mean episode length 213 -> ~260 steps).
  learning_rate: !!float 3e-5
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # gSDE: the exploration noise is a linear function of the policy's features with weights
  # redrawn every sde_sample_freq steps, so between redraws it varies smoothly with the state
  # instead of being 1 kHz white noise on the torques, which the dynamics filter away (little
  # exploration) and which is what the snap cost [m/s^4] punishes. Its price, measured: PPO's
  # clip fraction stays at 0.4-0.65 (0.1-0.3 with plain Gaussian noise), since the action
  # std moves with the features.
  use_sde: true
  # redraw the noise weights every 100 steps = 0.1 s (10 Hz, about the balance bandwidth)
  sde_sample_freq: 100
  # log_std_init -3 with ReLU 256x256 features gives an initial action noise std of ~0.2
  # (measured on this env's normalised observations): ~60 N m at the hips, ~300 N at the
  # knees, of the order of the static knee load (0.14 of the limit). The zoo's -2 gives ~0.5.
  policy_kwargs: "dict(log_std_init=-3, ortho_init=False, activation_fn=nn.ReLU,
                       net_arch=dict(pi=[256, 256], vf=[256, 256]))"
  # the paper's two costs of each training episode in monitor.csv (last-step info keys)
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalance-v0: *balance

# --- residual on TSID-Adm: one residual action per 10 ms ------------------------------------
# The residual env's defaults: the action a in [-1, 1]^4 adds residual_scale * a (0.01 of the
# torque limits) to the base controller's torques, held for policy_period = 10 control steps
# and low-pass filtered at 10 Hz; episodes are 600 policy steps (6 s), rewards summed per
# 10 ms. Time-based settings below are in those 10 ms steps.
VisoElasticBalanceResidual-v0: &residual
  normalize: true
  n_envs: 8
  # 1e6 policy steps = 10,000 s of simulated balancing (~1670 episodes)
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  # 256 steps (2.56 s) x 8 envs = 2048 samples per update
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  # 1 / (1 - gamma) = 100 steps = 1 s, the same horizon as from scratch
  gamma: 0.99
  # GAE window ~ 17 steps = 0.17 s
  gae_lambda: 0.95
  # Small steps, so that the early updates of an untrained critic do not drag the residual far
  # from 0 (SB3's PPO has no actor-freezing critic warm-up). Measured over 32k steps (16
  # updates, same evaluation episodes): at lin_1e-4 the evaluation state cost went from the
  # base's 1.5 mm to 7-9 mm (reward 5820 -> 4290); at lin_1e-5 it went to 1.2 mm (reward 5840).
  learning_rate: lin_1e-5
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # Plain Gaussian noise, no gSDE: the env already holds the residual 10 ms and filters it at
  # 10 Hz, so the noise reaching the torques is smooth, and PPO keeps well-behaved ratios.
  # Start as the base controller: ortho_init (SB3's default) gives the action head gain 0.01,
  # so the mean residual starts at ~0.005; log_std_init -2 gives std 0.14 of the residual
  # range, i.e. 0.14 % of the torque limits (~0.4 N m, ~2 N).
  policy_kwargs: "dict(log_std_init=-2, net_arch=dict(pi=[256, 256], vf=[256, 256]))"
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalanceResidual-v0: *residual
