"""The delay-MDP runner: twin + controller + ActionBuffer in virtual time.

Time model (the same as on the robot): at tick k the bridge samples s_k and applies the
action the buffer holds for tick k for one period. A decision taken from s_k cannot reach
tick k, so it plans for ticks k+d ... k+d+H^p-1, using the d actions still pending for
ticks k ... k+d-1 to predict s_{k+d}. One inference runs at a time: the next decision is
taken at tick k+d, or later if this inference has not finished; the planner node's
``DecisionSchedule`` decides when, here and there alike. With inference-time jitter,
a plan that takes longer than d periods arrives late: the ticks it misses play the previous
plan's tail, then the fallback (0 V), and its own actions for past ticks are dropped, exactly
what the ROS executor does with the same ActionBuffer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from rthcp_core.graph.action_buffer import ActionBuffer
from rthcp_core.graph.planner_logic import DecisionSchedule
from rthcp_core.validation import require_finite

#: plan_id of the hold plan that covers the first d ticks of an episode (robot at rest, 0 V)
HOLD_PLAN_ID = -1


class Controller(Protocol):
    """Something that turns (state, pending actions) into actions starting d ticks later."""

    def decide(self, state: np.ndarray, pending: list[float], explore: bool,
               start_tick: int | None = None) -> np.ndarray:
        """``start_tick``: the tick the returned actions start at (the decision's k + d)."""

    def reset(self) -> None:
        """A new episode: forget per-episode state (the planner's warm start)."""


@dataclass
class EpisodeResult:
    episode_return: float
    steps: int
    terminated: bool
    gaps: int
    late_plans: int
    decisions: int
    states: np.ndarray            # (steps + 1, 4) measured states
    actions: np.ndarray           # (steps,) executed normalised actions
    rewards: np.ndarray           # (steps,)
    late_decisions: int = 0       # decisions taken after their tick (the previous one ran on)


class DelayMDPRunner:
    """Runs episodes of the twin under d-step MPC, in virtual time."""

    def __init__(self, env, controller: Controller, delay_steps: int, period_s: float,
                 inference_time: Callable[[], float] | None = None,
                 fallback_action: float = 0.0):
        if delay_steps < 1:
            raise ValueError(f"delay_steps = {delay_steps!r}: must be >= 1")
        self.env = env
        self.controller = controller
        self.delay_steps = delay_steps
        self.period_s = period_s
        self.inference_time = inference_time
        self.fallback_action = fallback_action

    def _arrival_tick(self, decided_tick: int) -> int:
        """First tick whose sample time is at or after the plan's completion (> decided)."""
        if self.inference_time is None:
            return decided_tick + self.delay_steps    # always on time
        t_i = float(self.inference_time())
        return decided_tick + max(1, math.ceil(t_i / self.period_s - 1e-9))

    def run_episode(self, explore: bool, seed: int | None = None,
                    on_transition: Callable[..., None] | None = None,
                    on_step: Callable[[], None] | None = None) -> EpisodeResult:
        """One episode; ``on_transition(s, a, r, s', terminated)`` sees every real tick."""
        d = self.delay_steps
        obs, _ = self.env.reset(seed=seed)
        self.controller.reset()
        buffer = ActionBuffer(fallback_action=self.fallback_action)
        buffer.submit(HOLD_PLAN_ID, 0, [self.fallback_action] * d, current_tick=0)
        states, actions, rewards = [np.asarray(obs, dtype=float)], [], []
        # when to decide: the planner node's own rule (every d ticks, one inference at a
        # time, a decision due while one runs is taken at the first tick after it arrives)
        schedule = DecisionSchedule(d)
        in_flight: tuple[int, int, np.ndarray] | None = None   # (arrival, decided, actions)
        terminated = truncated = False
        tick = 0
        while not (terminated or truncated):
            if in_flight is not None and in_flight[0] <= tick:
                _, decided, plan = in_flight
                buffer.submit(decided, decided + d, plan, current_tick=tick)
                in_flight = None
                schedule.done()
            if schedule.on_state(tick=tick):
                plan = np.asarray(self.controller.decide(states[-1], buffer.pending(tick, d),
                                                         explore, start_tick=tick + d),
                                  dtype=float)
                require_finite("plan actions", plan)
                # never this tick: at the earliest the state of the next one finds it done
                in_flight = (self._arrival_tick(tick), tick, plan)
            action, _ = buffer.pop(tick)
            obs, reward, terminated, truncated, _ = self.env.step(np.array([action],
                                                                  dtype=np.float32))
            obs = np.asarray(obs, dtype=float)
            if on_transition is not None:
                on_transition(states[-1], action, float(reward), obs, bool(terminated))
            states.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            tick += 1
            if on_step is not None:
                on_step()
        stats = buffer.stats
        return EpisodeResult(
            episode_return=float(np.sum(rewards)), steps=tick, terminated=bool(terminated),
            gaps=stats.gaps, late_plans=stats.late_plans, decisions=schedule.decisions,
            late_decisions=schedule.late,
            states=np.asarray(states), actions=np.asarray(actions),
            rewards=np.asarray(rewards))


def make_runner(env, controller: Controller, delay_steps: int, period_s: float,
                jitter_samples_s=None, seed: int = 0) -> DelayMDPRunner:
    """A runner whose T_i is drawn from ``jitter_samples_s`` by a stream seeded with
    ``seed`` (no samples: every plan on time, d ticks after its decision)."""
    sampler = None
    if jitter_samples_s is not None and len(jitter_samples_s):
        sampler = empirical_inference_time(jitter_samples_s, np.random.default_rng(seed))
    return DelayMDPRunner(env, controller, delay_steps, period_s, inference_time=sampler)


def empirical_inference_time(samples_s, rng: np.random.Generator) -> Callable[[], float]:
    """Draw T_i from measured samples (with replacement): jitter as it was measured."""
    samples = np.asarray(samples_s, dtype=float)
    if samples.size == 0:
        raise ValueError("inference-time samples: empty")
    require_finite("inference-time samples", samples)
    return lambda: float(samples[rng.integers(0, samples.size)])
