"""What learns and decides: the models, TD3, the replay buffers, the planner, the controllers
and the learning schedule."""
