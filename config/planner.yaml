# planner: ros2 run rthcp_ros planner --ros-args --params-file config/planner.yaml
planner:
  ros__parameters:
    run_config: ""              # RunConfig YAML shared by the nodes ("" = the defaults)
    checkpoint: ""              # start from these weights ("" = random until /rthcp/checkpoint)
    calibration_plans: 50       # plans timed at start-up when delay_steps is 0
    calibration_margin: 1.5     # d = H_e,min(1.5 x T_i p99): the live graph is busier than the calibration
    explore_without_episode: true
    realtime_priority: 40       # SCHED_FIFO, below the bridge (50) and executor (45); 0 = normal
    diagnostics_period_s: 1.0
    algorithm: rthcp            # rthcp | td3 | rtpets | rttdmpc
    seed: 0
    delay_steps: 0              # d; 0 = calibrate: d = H_e,min from the measured T_i p99
    torch_threads: 1
    task:
      period_s: 0.02
      max_voltage_v: 4.0
    planner:
      population: 500           # P
      policy_samples: 50        # of P, rolled out with pi
      iterations: 3             # I
      horizon: 5                # H^p (must be >= d)
      elites: 50
      threads: 1
