# RT-HCP training on the simulated twin: every hyper-parameter, with its default.
# Loaded by `rthcp train --config config/train.yaml` and by `make demo-headless` (`rthcp
# demo`); the live `make demo` leaves the nodes' run_config empty and so runs on the same
# defaults. Each field is documented (with units) in rthcp_core/config.py, where it is
# also validated.

algorithm: rthcp
seed: 0
delay_steps: 0
inference_jitter: false
torch_threads: 1

task:
  period_s: 0.02
  episode_steps: 500
  max_voltage_v: 4.0
  reset_noise: 0.1
  rotor_limit_cos: -0.4
  success_return: 300.0
  velocity_estimate: midpoint    # or filter: the robot's velocity filter, the paper's state
  #                                (docs/design.md, "Rates from the midpoint estimator")

physics:
  rotor_length_m: 0.085
  pendulum_length_m: 0.129
  rotor_mass_kg: 0.095
  pendulum_mass_kg: 0.024
  rotor_inertia_kgm2: 0.0002306
  pendulum_inertia_kgm2: 0.00013313
  motor_resistance_ohm: 8.4
  torque_constant_nm_per_a: 0.042
  back_emf_v_s_per_rad: 0.042
  gravity_m_s2: 9.8

twin:
  substeps: 10
  rotor_viscous_nms: 0.0005
  pendulum_viscous_nms: 5.0e-05
  rotor_coulomb_nm: 0.001
  pendulum_coulomb_nm: 5.0e-05
  cable_stiffness_nm_per_rad: 0.0015
  cable_damping_nms: 0.0002
  actuator_lag_s: 0.005
  param_errors:
    pendulum_mass_kg: 1.08
    rotor_inertia_kgm2: 1.12
    pendulum_inertia_kgm2: 1.06
    motor_resistance_ohm: 1.05
  encoder_counts: 2048
  velocity_cutoff_rad_s: 50.0
  angle_noise_counts: 0.3

model:
  kind: hybrid
  hidden_units: 16
  hidden_layers: 4
  prior_substeps: 1
  learning_rate: 0.001
  batch_size: 256
  fit_epochs: 30
  max_fit_steps: 2000
  rollout_steps: 3
  aphynity_lambda0: 1.0
  aphynity_tau: 1.0

td3:
  hidden_sizes:
  - 400
  - 300
  actor_lr: 0.001
  critic_lr: 0.001
  gamma: 0.99
  tau: 0.01            # the paper's is 0.005 (docs/design.md, "Target-network rate")
  policy_noise: 0.2
  noise_clip: 0.5
  policy_delay: 2
  batch_size: 256
  exploration_noise_start: 0.5
  exploration_noise_end: 0.1
  exploration_decay_steps: 15000
  # not in the paper: keeps the actor's tanh out of saturation; 0 = off
  # (docs/design.md, "Actor saturation guard")
  actor_preactivation_l2: 0.001

planner:
  population: 500
  policy_samples: 50
  iterations: 3
  horizon: 5
  elites: 50
  temperature: 0.5
  init_std: 0.5
  min_std: 0.05
  policy_noise_std: 0.1
  gamma: 0.99
  warm_start: true
  dtype: float32
  threads: 1
  torch_compile: true

schedule:
  total_steps: 20000
  learning_starts: 1000
  updates_per_step: 1
  model_fit_every: 1000
  model_fit_first: 500
  imagination_every: 1000
  imagination_rollouts: 256
  imagination_horizon: 10
  imagination_updates: 1000   # the paper gives no count (docs/design.md, "Imagined updates")
  eval_every: 2500
  eval_episodes: 5
  final_eval_episodes: 10
  checkpoint_every: 5000
  stop_return: 0.0
  background_eval: true    # evaluations in a second process, beside the training (same rows)


# RT-PETS (algorithm: rtpets): PETS's published settings; a 2-core CPU runs the
# preset in config/rtpets_cpu.yaml instead (a decision here takes seconds)
pets:
  members: 5
  hidden_units: 200
  hidden_layers: 4
  learning_rate: 0.001
  batch_size: 256
  weight_decay: [2.5e-05, 5.0e-05, 7.5e-05, 7.5e-05, 0.0001]
  logvar_bound_weight: 0.01
  fit_epochs: 5
  max_fit_steps: 5000
  holdout_share: 0.0
  particles: 20
  horizon: 15
  population: 400
  iterations: 5
  elite_share: 0.1
  alpha: 0.1
  init_std: 0.5
  stop_variance: 0.001
  warm_start: true
  threads: 1

# RT-TDMPC (algorithm: rttdmpc): TD-MPC's published settings; the CPU preset is
# config/rttdmpc_cpu.yaml
tdmpc:
  latent_dim: 50
  encoder_hidden: 256
  mlp_hidden: 512
  horizon: 5
  batch_size: 512
  learning_rate: 0.001
  grad_clip_norm: 10.0
  consistency_coef: 2.0
  reward_coef: 0.5
  value_coef: 0.1
  rho: 0.5
  gamma: 0.99
  tau: 0.01
  target_update_every: 2
  iterations: 6
  samples: 512
  policy_share: 0.05
  elites: 64
  temperature: 0.5
  momentum: 0.1
  init_std: 2.0
  std_start: 0.5
  std_end: 0.05
  std_decay_steps: 25000
  policy_std: 0.05
  policy_noise_clip: 0.3
  seed_steps: 1000
  warm_start: true
