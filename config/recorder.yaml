# recorder: ros2 run rthcp_ros recorder --ros-args --params-file config/recorder.yaml
# (the same bag as: ros2 bag record -s mcap --max-bag-duration 30 <topics>)
recorder:
  ros__parameters:
    output: runs/bags           # each run records runs/bags/<bag_name>/
    bag_name: ""                # "" = rthcp_<YYYYmmdd_HHMMSS>
    topics: [/furuta/joint_states, /furuta/command, /rthcp/plan, /rthcp/episode,
             /rthcp/checkpoint, /diagnostics]
    max_bag_duration_s: 30.0    # close a split after 30 s (0 = never) ...
    split_on_episode: true      # ... and before every episode start record
    chunk_duration_s: 1.0       # a crash loses at most about 1 s
    diagnostics_period_s: 1.0
