"""What outlives a process: checkpoints and rosbag2 (mcap) bags."""
