"""How far a run's critics have come: the value of balancing upright, at rest, along theta.

    .venv/bin/python test/benchmarks/critic_values.py RUN/checkpoints/X.pt [...]

For each checkpoint, min(Q1, Q2)(s, pi(s)) at s = (theta, pi, 0, 0) for theta from -1.2 to
1.2 rad, and pi(s) there. Balancing for ever at the centre is worth about
sum_k gamma^k r ~ 1 / (1 - gamma) = 100 (r is about 1 there, gamma = 0.99); a critic well
below that has not yet propagated the long-run reward, and with it the small long-run cost
of resting the rotor away from the centre (0.5 (cos theta - 1)^2 in the cost: 0.6 % of the
reward per step at 0.57 rad).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rthcp_core.headless.trainer import load_policy  # noqa: E402

THETAS_RAD = np.linspace(-1.2, 1.2, 13)


def value_profile(checkpoint: str) -> dict:
    config, learner = load_policy(checkpoint)
    states = np.zeros((THETAS_RAD.size, 4))
    states[:, 0] = THETAS_RAD
    states[:, 1] = math.pi
    states = torch.as_tensor(states, dtype=torch.float32)
    with torch.no_grad():
        values = learner.agent.value(states).numpy()
        actions = learner.agent.policy(states).reshape(-1).numpy()
    return {"delay_steps": config.delay_steps, "values": values, "actions": actions,
            "converged_value": 1.0 / (1.0 - config.td3.gamma)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("theta (rad)   " + " ".join(f"{t:6.2f}" for t in THETAS_RAD))
    for checkpoint in args.checkpoints:
        profile = value_profile(checkpoint)
        centre = int(np.argmin(np.abs(THETAS_RAD)))
        print(f"{checkpoint} (d = {profile['delay_steps']}): V at the centre "
              f"{profile['values'][centre]:.1f} of about {profile['converged_value']:.0f}, "
              f"highest at theta = {THETAS_RAD[int(np.argmax(profile['values']))]:+.1f} rad")
        print("  V(s)        " + " ".join(f"{v:6.2f}" for v in profile["values"]))
        print("  pi(s)       " + " ".join(f"{a:6.3f}" for a in profile["actions"]))


if __name__ == "__main__":
    main()
