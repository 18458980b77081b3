"""Everything that runs without ROS: the virtual-time runner, training, evaluation,
calibration, comparison, metrics, plots and the ``rthcp`` command line."""
