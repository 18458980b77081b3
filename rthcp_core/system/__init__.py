"""The pendulum: its physics, the learning task on it, the sensors, and the simulated twin."""
