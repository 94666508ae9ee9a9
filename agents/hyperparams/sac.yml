# SAC for residual RL on FlexLink, in rl-baselines3-zoo's format: `flexarm train --algo sac` and
# `python -m rl_zoo3.train --algo sac --env FlexLinkResidual-v0 --gym-packages agents --conf-file
# agents/hyperparams/sac.yml` both read it (agents/config.py documents the keys; numbers as YAML numbers:
# 1.0e-3, not 1e-3)
FlexLinkResidual-v0:
  n_timesteps: 6000           # agent steps (decisions of 10 ms): 2000 of warm-up, 4000 of learning (12 episodes
                              # of 5 s); the validation return levels off within them
  n_envs: 4                   # side by side in one batched env (agents.residual_vector), 2 of them nominal
  policy: MlpPolicy
  policy_kwargs: {net_arch: [64, 64]}
  env_kwargs:
    scenario: combined
    level: medium
    randomize: true
    scale: 80.0               # N m of residual authority (a = 1); 40 N m saturated 6.5 % of the time
    decision_period: 10       # env steps (ms) per decision
    include_tau_base: true
    observation: full         # the whole env observation (+ tau_base, residual, mean error): the reference
                              # features let the correction be feedforward-like (less feedback on the modes)
    reward_scale: 100.0       # reward = -100 sum e^2 over the held steps (errors in units of 0.1 rad)
    reward_weights: {tracking: 1.0, deflection: 0.0, effort: 0.0}
    smoothness_penalty: 20.0  # - 20 (a - a_prev)^2 per decision: steps of the held residual excite the modes
    residual_penalty: 20.0    # - 20 a^2 per decision: a correction must pay for itself (no-harm); with
                              # scale 80 both penalties cost a torque what 5 did at scale 40
    slow_time_constant: 0.5   # s: adds the low-passed e and e theta_d_ddot (memory the MLP lacks)
    nominal_fraction: 0.5     # half of the training episodes on the nominal plant (no-harm)
    residual_time_constant: 0.01  # s: the held residual passes a first-order low-pass (no torque steps)
    base_disturbance_bandwidth: 100.0  # rad/s: the base is the composite with the hub disturbance observer
                              # (composite_dob); chosen on VAL_SEEDS[:20] over the composite and adaptive_dob
    vibration_hp_penalty: 3000.0  # 1/m^2: - 3000 sum w_hp^2, the tip deflection high-passed at 3 Hz from 0.5 s
                              # (the vibration metric's filter); 10000 and 30000 tracked far worse on VAL
    gate_error: 0.02          # rad: the correction times min(1, E^2 / 0.02^2), E the RMS of the tracking error
    gate_time_constant: 1.0   # s: over this time constant (chosen on VAL over 0 and 0.03 rad)
  callback:                   # agents.zoo.ResidualStart runs flexarm train's start under rl-zoo3 too
    - agents.zoo.ResidualStart:
        zero_init: true             # the initial deterministic policy is a = 0: the composite controller
        warmup_steps: 2000          # transitions with a = 0 + noise before learning
        warmup_noise: 0.3
        warmup_gradient_steps: 1000 # critic-only updates on them (actor frozen)
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 0
  batch_size: 256
  tau: 0.01
  gamma: 0.98                 # horizon ~50 decisions = 0.5 s
  train_freq: 1
  gradient_steps: 2           # per vec-env step of 4 transitions: 0.5 updates per transition
  ent_coef: auto

# the recipe on the two-link arm (FlexArm-v0; `flexarm train --env FlexArm-v0`): the one-link recipe's warm-up
# and SAC settings, on the plain arm composite as the base (the one-link recipe's DOB base and tip penalties are
# settings of the one-link task only) with one correction per joint; its budget, scale, residual penalty and error
# gate chosen on VAL_SEEDS[:20] arm plants over 3 training seeds (docs/residual_rl.md, "Recipe candidates, on VAL
# only")
FlexArmResidual-v0:
  n_timesteps: 12000          # agent steps (decisions of 10 ms): 2000 of warm-up, 10000 of learning (twice the
                              # one-link budget)
  n_envs: 4                   # side by side in one batched env (agents.residual_vector), 2 of them nominal
  policy: MlpPolicy
  policy_kwargs: {net_arch: [64, 64]}
  env_kwargs:
    scenario: combined
    level: medium
    randomize: true
    scale: 0.8                # N m on every joint: 0.04 of its 20 N m max_torque (a quarter of the default
                              # DEFAULT_SCALE_FRACTION, 0.16: less harm on the nominal arm on VAL)
    reference: null           # the arm's own default reference, one per joint (not the one link's 1 Hz sine)
    decision_period: 10       # env steps (ms) per decision
    include_tau_base: true
    observation: full
    reward_scale: 100.0       # reward = -100 sum e^2 over the held steps and the joints
    reward_weights: {tracking: 1.0, deflection: 0.0, effort: 0.0}
    residual_penalty: 16.0    # - 16 sum_j a_j^2 per decision: a correction must pay for itself (less harm on
                              # the nominal arm on VAL than 0, 1, 4 and 8)
    slow_time_constant: 0.5   # s: the low-passed e and e theta_d_ddot of each joint
    nominal_fraction: 0.5     # half of the training episodes on the nominal arm (no-harm)
    residual_time_constant: 0.01  # s: the held residual passes a first-order low-pass (no torque steps)
    gate_error: 0.03          # rad: each joint's correction times min(1, E^2 / 0.03^2), E the RMS of its error
    gate_time_constant: 1.0   # s: over this time constant (the arm the composite tracks within 0.03 rad keeps it)
  callback:
    - agents.zoo.ResidualStart:
        zero_init: true             # the initial deterministic policy is a = 0: the arm composite
        warmup_steps: 2000
        warmup_noise: 0.3
        warmup_gradient_steps: 1000
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 0
  batch_size: 256
  tau: 0.01
  gamma: 0.98
  train_freq: 1
  gradient_steps: 2
  ent_coef: auto

# flexarm train's own run settings: rl-zoo3 reads only the env id's section above (it takes --eval-freq,
# --eval-episodes and --save-freq on its command line instead)
flexarm_train:
  eval_freq: 2000             # agent steps between evaluations on the validation plants (VAL_SEEDS)
  n_eval_episodes: 5
  checkpoint_freq: 25000
