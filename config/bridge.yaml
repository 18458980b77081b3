# bridge: ros2 run rthcp_ros bridge --ros-args --params-file config/bridge.yaml
bridge:
  ros__parameters:
    backend: sim              # sim: the twin on a wall-clock 50 Hz timer | serial: the robot
    run_config: ""            # RunConfig YAML shared by the nodes ("" = the defaults)
    auto_reset: true          # start the next episode by itself when one ends
    max_episodes: 0           # 0 = run until stopped
    eval_every: 5             # every 5th episode is a noise-free evaluation episode
    realtime_priority: 50     # SCHED_FIFO priority of every thread of the node (0 = normal; falls back with a warning)
    wait_for_subscribers: 0   # hold the first tick until /furuta/joint_states has this many subscribers
    diagnostics_period_s: 1.0
    seed: 0
    task:
      period_s: 0.02
      episode_steps: 500
      max_voltage_v: 4.0
    safety:
      max_voltage_v: 4.0      # |command| above this is refused (over_voltage: zero) or clamped
      over_voltage: zero
      rotor_limit_rad: 2.0    # beyond: 0 V and the episode terminates; must be >= the task's limit, arccos(task.rotor_limit_cos) = 1.98
      rotor_rearm_rad: 1.5    # the trip clears once the rotor is back within this
      command_timeout_ticks: 2  # no command for more than 2 ticks: 0 V
    serial:
      port: /dev/ttyACM0      # backend: serial only
      stall_timeout_s: 0.5    # no valid frame for this long (nothing waiting to be read): an outage, port kept open
      stall_reopen_s: 2.0     # silent this long: reopen the port (an unplug is an I/O error, seen at once)
      clock_drift_ppm: 200.0  # device clock up to this much slower than the host's; a ceramic-resonator board (Arduino Mega, Uno) needs 5000
      spin_before_state_s: 0.001  # poll from 1 ms before each State is due (to 1 ms after) instead of sleeping: the pty read then waits 0.07 ms, not 0.16 (p50); about 5 % of a core
