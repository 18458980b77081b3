# learner: ros2 run rthcp_ros learner --ros-args --params-file config/learner.yaml
learner:
  ros__parameters:
    run_config: ""              # RunConfig YAML shared by the nodes ("" = the defaults)
    bag_dir: runs/bags          # the recorder's output (or one `ros2 bag record -s mcap` bag)
    checkpoint_dir: runs/checkpoints
    poll_period_s: 1.0          # scan for newly closed splits this often
    stale_split_s: 10.0         # an unfinished split untouched this long counts (writer died)
    announce_period_s: 10.0     # at most one checkpoint / announcement per this long
    keep_checkpoints: 5
    nice: 10                    # the planner and the bridge come first
    diagnostics_period_s: 1.0
    algorithm: rthcp            # rthcp | td3 | rtpets | rttdmpc (the same as the planner's)
    seed: 0
    torch_threads: 1
    schedule:
      learning_starts: 1000     # TD3 updates once this many real transitions exist
      updates_per_step: 1
      model_fit_first: 500
      model_fit_every: 1000
      imagination_every: 1000
