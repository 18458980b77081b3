# executor: ros2 run rthcp_ros executor --ros-args --params-file config/executor.yaml
executor:
  ros__parameters:
    run_config: ""            # RunConfig YAML shared by the nodes ("" = the defaults)
    out_of_bounds: clamp      # plan efforts beyond +-task.max_voltage_v: clamp (and count) | refuse
    fallback_voltage_v: 0.0   # sent on a tick no plan covers (a gap)
    realtime_priority: 45     # SCHED_FIFO priority (0 = normal; falls back with a warning)
    diagnostics_period_s: 1.0
    task:
      period_s: 0.02          # must match the bridge
      max_voltage_v: 4.0      # normalised action 1 = this many volts
