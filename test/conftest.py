"""Shared test setup: one torch thread, so results and speed do not depend on the machine."""
import torch

torch.set_num_threads(1)
