from_scratch: false
seed: 100
algo: sac
n_timesteps: 50000
n_envs: 4
net_arch:
- 64
- 64
env:
  scenario: combined
  level: medium
  randomize: true
  scale: 40.0
  decision_period: 10
  include_tau_base: true
  max_tracking_error: 1.5707963267948966
  reference: sine
  reward_scale: 100.0
  reward_weights:
    tracking: 1.0
    deflection: 0.0
    effort: 0.0
  smoothness_penalty: 5.0
  residual_penalty: 1.0
  residual_time_constant: 0.01
  observation: errors
  nominal_fraction: 0.3
zero_init: true
warmup_steps: 2000
warmup_noise: 0.3
warmup_gradient_steps: 1000
normalize: false
eval_freq: 5000
n_eval_episodes: 5
checkpoint_freq: 25000
hyperparams:
  learning_rate: 0.001
  buffer_size: 100000
  learning_starts: 0
  batch_size: 256
  tau: 0.01
  gamma: 0.98
  train_freq: 1
  gradient_steps: 2
  ent_coef: auto
