# PPO hyperparameters for viscobal, in rl-baselines3-zoo's format (rl_zoo3 2.9: one entry per
# env id, read by both `viscobal train ppo|residual-ppo` and `python -m rl_zoo3.train --algo ppo
# --gym-packages viscobal_env --conf-file <this file>`, so a zoo run and a viscobal run use the
# same settings).
#
# Starting point: the zoo's Hopper-v4 entry (normalize, 8 envs); the values below are reasoned
# choices checked by the short runs quoted with them (one seed each: a smoke measurement, not a
# tuning study). No env_wrapper: the time limit is a truncation, which SB3 bootstraps.

# --- from scratch: joint targets every 10 ms -----------------------------------------------
# Measured (the shipped agents/trained/ppo, 3 seeds x 500k steps, 4.5-10.6 min each on the
# shared 2 cores): evaluation falls 80-90 % -> 0 % by 200k steps on the training distribution
# below, state cost 1.1-2.3 mm at 500k -- but the snap cost rises to 1-1.5e5 m/s^4, 10-1000x
# the paper's controllers'. (On the first, noiseless distribution: the same within 300k steps.) The first version of this entry (raw torques every 1 ms, gSDE, lr 3e-5) still
# fell in every evaluation episode after 700k steps; raw 1 kHz torques give no gravity support
# at a = 0 and 1 kHz exploration noise wrecks the snap cost.
VisoElasticBalance-v0: &balance
  # The env's learning options (viscobal_env/actions.py): actions are joint targets about the
  # reset posture tracked by the 1 kHz joint PD, a = 0 holds the posture; the agent decides
  # every 10 ms; the targets are low-passed at 4 Hz before the PD (an 11 Hz cut-off let the
  # snap cost reach 7e5 m/s^4).
  env_kwargs:
    action_mode: joint_targets
    policy_period: 10
    action_smoothing: lowpass
    smoothing_hz: 4.0
    # The training distribution (issue 13; viscobal_env/randomization.py): ground stiffness
    # log-uniform over [0.01, 1] (the env's default, soft to stiff), the published sensor noise
    # in half the episodes, each noisy one with the paper's 30 Hz torque filter, the published
    # joint Coulomb friction in half the episodes (independently), the initial CoM speed in
    # [0, 0.2] m/s in either direction (the study's is 0.109 m/s) and a lateral push
    # (20-80 N for 0.05-0.2 s, at 0.5-3 s) in 30 % of the episodes.
    noise_probability: 0.5
    filter_with_noise: true
    coulomb_probability: 0.5
    init_com_speed_range: [0.0, 0.2]
    random_direction: true
    push_probability: 0.3
    push_force_range: [20.0, 80.0]
  # Observations range over ~1e-3 (m) to ~1e5 (N/s): normalise them. Returns reach ~6e3 (a
  # bounded reward in [0, 1] per 1 ms, summed over 10 ms, -100 on a fall): normalise them too
  # (VecNormalize gets gamma below, as in the zoo).
  normalize: true
  # 8 envs: one policy forward serves 8 env steps, and 8 decorrelated episodes feed each update
  n_envs: 8
  # 5e5 steps of 10 ms = 5000 s of simulated balancing (~830 episodes), ~5 min on 2 cores
  n_timesteps: !!float 5e5
  policy: 'MlpPolicy'
  # 256 steps x 8 envs = 2048 samples (20 s of simulated time) per update
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  # 1 / (1 - gamma) = 100 steps of 10 ms = 1 s: the time scale on which a push is recovered or
  # a fall develops on soft ground
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # Plain Gaussian noise: held 10 ms and low-passed, it reaches the joints smoothly already
  use_sde: false
  # log_std_init -1: std 0.37 of the target range (0.07 rad at the hips, 18 mm at the knees)
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[256, 256], vf=[256, 256]))"
  # the paper's two costs of each training episode in monitor.csv (last-step info keys)
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalance-v0: *balance

# --- residual on TSID-Adm: one residual action per 10 ms ------------------------------------
# The residual env's defaults: the action a in [-1, 1]^4 adds residual_scale * a (0.01 of the
# torque limits) to the base controller's torques, held for policy_period = 10 control steps
# and low-pass filtered at 10 Hz; episodes are 600 policy steps (6 s), rewards summed per
# 10 ms. Time-based settings below are in those 10 ms steps.
VisoElasticBalanceResidual-v0: &residual
  # the same training distribution as from scratch (the residual env takes the base env's
  # arguments, except the action settings it owns)
  env_kwargs:
    # The residual may reach 5 % of the torque limits (15 N m at the hips, 75 N at the knees),
    # five times the env's default: on this distribution TSID-Adm alone falls in half of the
    # evaluation episodes (stiff ground with noise or Coulomb friction, pushes), and at 1 % with
    # lr lin_3e-6 / log_std_init -3 the residual learned nothing in 150k steps (falls 50 % at 0,
    # 50k, 100k and 150k). At 5 % with the settings below: falls 50 % -> 20 % by 150k steps.
    # Also tried, not shipped: 1 % at lin_3e-5 (2 seeds x 300k): falls 50 % -> 40 % on the
    # evaluation episodes, and like the shipped 5 % it topples TSID-Adm on stiff ground (falls
    # within 0.6 s where the base stands) and adds one fall in 30 fresh episodes.
    residual_scale: 0.05
    # The gate (gate_com_error, agents/residual.py; docs/residual.md has the measurements): the
    # residual acts only once TSID-Adm's own estimated CoM error passes 35 mm, fully from 70 mm
    # (over 60 episodes of this distribution the base's error stayed below 31 mm in every
    # episode it stood). On this distribution, 3 seeds x 300k each at 5 % and at 20 %: no fall
    # rescued in 30 fresh episodes (train.residual_vs_base), and in the one standing episode
    # with the gate open the costs rose (5 %: state x1.003-1.08, snap x1.003-35; 20 %: two seeds
    # toppled it). Shipped instead as agents/trained/residual-ppo-gated (this entry with the
    # --timesteps and --env-kwargs of its cards, agents/trained/README.md): the gate at 20 %
    # authority, trained 1.5M steps on TSID-Adm's hard conditions (alpha in [0.1, 1], noise in
    # every episode) with the reward's kernels widened to the base's own costs there
    # (reward_widths state 20 mm, snap 3000 m/s^4: at the defaults, 5 mm and 200 m/s^4, both
    # kernels are ~0 on that distribution, so the reward saw only survival).
    # The training distribution (issue 13; viscobal_env/randomization.py): ground stiffness
    # log-uniform over [0.01, 1] (the env's default, soft to stiff), the published sensor noise
    # in half the episodes, each noisy one with the paper's 30 Hz torque filter, the published
    # joint Coulomb friction in half the episodes (independently), the initial CoM speed in
    # [0, 0.2] m/s in either direction (the study's is 0.109 m/s) and a lateral push
    # (20-80 N for 0.05-0.2 s, at 0.5-3 s) in 30 % of the episodes.
    noise_probability: 0.5
    filter_with_noise: true
    coulomb_probability: 0.5
    init_com_speed_range: [0.0, 0.2]
    random_direction: true
    push_probability: 0.3
    push_force_range: [20.0, 80.0]
  normalize: true
  n_envs: 8
  # 3e5 policy steps = 3000 s of simulated balancing (~500 episodes): the base controller runs
  # at 1 kHz inside every step, so this is ~15 min on one core of this machine
  n_timesteps: !!float 3e5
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
  # from 0. (train.callbacks.ResidualWarmStart adds the residual-RL start SB3's PPO lacks: the
  # action head zeroed and critic-only updates first; named under this entry's `callback` key,
  # or with --params, it is not part of the shipped settings: on the gated residual's hard
  # conditions, 3 seeds x 1.5M, the first actor update after 100k critic-only steps lowered the
  # evaluation return already, and the runs ended no better; agents/trials/README.md,
  # gated-residual-warm-start.) Measured over 32k steps (16
  # updates, same evaluation episodes): at lin_1e-4 the evaluation state cost went from the
  # base's 1.5 mm to 7-9 mm (reward 5820 -> 4290); at lin_1e-5 it went to 1.2 mm (reward 5840).
  # On the first training distribution (the env's defaults: noiseless, no pushes, where the
  # base never fell), lin_1e-5 with log_std_init -2 and a 1 % residual took the evaluation
  # falls from 0 to 30 % in 100k steps, while lin_3e-6 with log_std_init -3 kept the base's
  # level and learned nothing. On the study's distribution the base falls in half of the
  # episodes, and a 5 % residual learns at lin_3e-5 (see env_kwargs).
  learning_rate: lin_3e-5
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  # Plain Gaussian noise, no gSDE: the env already holds the residual 10 ms and filters it at
  # 10 Hz, so the noise reaching the torques is smooth, and PPO keeps well-behaved ratios.
  # Start as the base controller: ortho_init (SB3's default) gives the action head gain 0.01,
  # so the mean residual starts at ~0.005; log_std_init -2 gives std 0.14 of the residual
  # range, i.e. 0.7 % of the torque limits at residual_scale 0.05 (~2 N m, ~10 N), held 10 ms
  # and low-passed at 10 Hz.
  policy_kwargs: "dict(log_std_init=-2, net_arch=dict(pi=[256, 256], vf=[256, 256]))"
  monitor_kwargs: "dict(info_keywords=('episode_state_cost', 'episode_snap_cost'))"

ViscoElasticBalanceResidual-v0: *residual
