"""RT-HCP hybrid planner: CEM over a physics-informed model, seeded by pi, with d-step MPC.

``plan`` is one function of tensors (the TD-MPC2 shape): predict the start state s_{k+d} by
rolling the model through the d actions still pending, then run CEM over H^p actions from
there. A share of the population is pi rolled through the model (with small noise); the
rest is drawn from a Gaussian refitted on the softmax-weighted elites. A sequence scores

    G = sum_t gamma^t r_t + gamma^H min(Q1, Q2)(s_H, pi(s_H)),   r_t = task.reward(s_{t+1}, a_t)

``r_t`` is what the environment pays for the transition (s_t, a_t) -> s_{t+1} (the project's
reward convention, task.reward), which is also what the critics were trained on, so the
bootstrap completes the same sum. A trajectory that crosses the rotor limit is paid for the
transition that crossed it, then nothing, and gets no bootstrap.

Speed is the point of this module (the plan must fit inside d control periods), and at
these sizes every torch op costs about a microsecond of dispatch whatever its size, so the
work is arranged by op count:

* pi's share of the population does not depend on the CEM distribution, so it is rolled out
  and scored once per plan, in the same model calls as the first iteration's samples; later
  iterations only re-draw, re-roll and re-score the Gaussian share;
* rewards, terminations, masks and discounting run once per iteration on the whole [H, N]
  trajectory, not once per step; no host sync inside the loops;
* states are columns, [4, N], inside the plan (``model.step(..., dim=0)``): each component
  is contiguous, so Inductor vectorises the prior's RK4, the features and the reward.
  Over interleaved [N, 4] rows it wrote scalar loops, 3 times slower (0.4 ms of a plan);
* the whole decision after the random draws (``_cem``) is one pure function of tensors,
  so ``cfg.torch_compile`` (the default) hands it to ``torch.compile`` unchanged. Inductor
  fuses the model's element-wise ops, which almost halves a plan (18 -> 10.5 ms at the
  paper's settings); compiling needs a C++ compiler and takes about a minute the first time
  (seconds from Inductor's cache), paid in ``warmup``. Where it fails the planner says why,
  once, and plans eagerly: same decisions, almost twice the time.

What is returned is the best sequence scored, not the weighted mean: it is a trajectory the
model actually evaluated, so its predicted return is known, and the mean of a multi-modal
elite set (swing left / swing right) can be a sequence no sample scored well. One pi rollout
is noise-free, so the returned plan never scores below pi's own. The refitted mean is
returned too, for the next plan's warm start.
"""
from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol

import numpy as np
import torch

from rthcp_core.config import PlannerConfig, TaskConfig
from rthcp_core.system import task as task_fn
from rthcp_core.validation import InvalidInput, require_finite

log = logging.getLogger(__name__)


class DynamicsModel(Protocol):
    def step(self, state: torch.Tensor, action: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """state [4, n] with ``dim=0`` (as the planner calls it), normalised action [n] ->
        next state [4, n]."""


Actor = Callable[[torch.Tensor], torch.Tensor]                  # features [B, 6] -> [B, 1]
Critic = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]   # (features, [B, 1]) -> [B, 1]


#: the score of a rollout whose return is not finite (the model diverged): finite, so a
#: softmax over elites that all diverged still gives finite weights
DIVERGED_RETURN = -1e9


@dataclass(frozen=True)
class PlanResult:
    """One decision: actions for ticks k+d ... k+d+H^p-1 and what the planner believed."""

    actions: np.ndarray          # [H^p] normalised, in [-1, 1]: the best sequence scored
    start_state: np.ndarray      # [4] predicted s_{k+d}, the state the actions start from
    mean: np.ndarray             # [H^p] final CEM mean (the next plan's warm start)
    predicted_return: float      # model-predicted G of ``actions``
    elite_return: float          # mean G of the last iteration's elites


@dataclass(frozen=True)
class _Nets:
    """What the kernels evaluate besides the model (one argument keeps them compilable)."""

    actor: Actor
    critic1: Critic
    critic2: Critic
    bfloat16: bool


def _autocast(nets: _Nets):
    """bf16 autocast for the actor/critics only; the model and the reward stay fp32."""
    if nets.bfloat16:
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _policy(nets: _Nets, states: torch.Tensor) -> torch.Tensor:
    """pi(s) [n] of states as columns [4, n] (the networks take rows: a transposed view)."""
    with _autocast(nets):
        return nets.actor(task_fn.features(states, 0).t()).reshape(-1).float()


def _terminal_value(nets: _Nets, states: torch.Tensor) -> torch.Tensor:
    """min(Q1, Q2)(s, pi(s)) [n] of states as columns [4, n]."""
    with _autocast(nets):
        feats = task_fn.features(states, 0).t()
        act = nets.actor(feats)
        q = torch.minimum(nets.critic1(feats, act), nets.critic2(feats, act))
    return q.reshape(-1).float()


def _score(next_states: torch.Tensor, actions: torch.Tensor, nets: _Nets,
           discounts: torch.Tensor, gamma_h: float, task: TaskConfig) -> torch.Tensor:
    """G [n] of trajectories s_1..s_H [H, 4, n] under actions a_0..a_{H-1} [H, n]."""
    rewards = task_fn.reward(next_states, actions, dim=1)               # r_t, [H, n]
    # alive[t]: s_1..s_{t+1} all within the rotor limit
    alive = task_fn.terminated(next_states, task, dim=1).logical_not_().cumprod(0)
    if rewards.shape[0] > 1:
        rewards[1:].mul_(alive[:-1])           # r_t is paid if s_1..s_t were in bounds
    returns = torch.addcmul(discounts @ rewards, alive[-1],
                            _terminal_value(nets, next_states[-1]), value=gamma_h)
    # a rollout the model sent to inf / NaN scores NaN, which topk ranks above every
    # finite return: it is scored far below any real one instead (one op on [n])
    return torch.nan_to_num_(returns, nan=DIVERGED_RETURN, posinf=DIVERGED_RETURN,
                             neginf=DIVERGED_RETURN)


def _rollout_with_policy(start: torch.Tensor, cem_actions: torch.Tensor,
                         policy_noise: torch.Tensor, model: DynamicsModel, nets: _Nets,
                         discounts: torch.Tensor, gamma_h: float, task: TaskConfig
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """First iteration: pi's share (rows [:n_pi]) and the Gaussian share in one batch.

    Returns (actions [H, P], G [P]); pi's actions are chosen step by step as it goes.
    """
    horizon, n_pi = policy_noise.shape
    state = start.reshape(4, 1).expand(4, n_pi + cem_actions.shape[1])
    states, actions = [], []
    for t in range(horizon):
        # at t = 0 every column is the start state: pi once, not n_pi times (0.08 vs 0.26 ms)
        a_pi = (_policy(nets, start.reshape(4, 1) if t == 0 else state[:, :n_pi])
                + policy_noise[t]).clamp_(-1.0, 1.0)
        action = torch.cat((a_pi, cem_actions[t]))
        state = model.step(state, action, 0)
        states.append(state)
        actions.append(action)
    actions_t = torch.stack(actions)
    return actions_t, _score(torch.stack(states), actions_t, nets, discounts, gamma_h, task)


def _rollout(start: torch.Tensor, actions: torch.Tensor, model: DynamicsModel, nets: _Nets,
             discounts: torch.Tensor, gamma_h: float, task: TaskConfig) -> torch.Tensor:
    """G [n] of open-loop sequences actions [H, n] from ``start``."""
    state = start.reshape(4, 1).expand(4, actions.shape[1])
    states = []
    for t in range(actions.shape[0]):
        state = model.step(state, actions[t], 0)
        states.append(state)
    return _score(torch.stack(states), actions, nets, discounts, gamma_h, task)


def predict_start_state(state: torch.Tensor, pending_actions: torch.Tensor,
                        model: DynamicsModel) -> torch.Tensor:
    """d-step bookkeeping: s_{k+d} = the model rolled from s_k through the d pending actions."""
    s = state.reshape(4, 1)
    for i in range(pending_actions.shape[0]):
        s = model.step(s, pending_actions[i:i + 1], 0)
    return s.reshape(4)


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """torch's intra-op threads set to ``threads`` for the block, as they were after it: a
    planner plans with its own thread count whatever the caller runs with."""
    before = torch.get_num_threads()
    if before != threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if before != threads:
            torch.set_num_threads(before)


def warm_start_shift(start_tick: int | None, previous_start_tick: int | None) -> int | None:
    """Ticks between the previous plan's first tick and this one's (None: unknown, a
    planner then shifts by d): after a late plan consecutive plans start more than d apart."""
    if start_tick is None or previous_start_tick is None:
        return None
    return max(int(start_tick) - previous_start_tick, 1)


def shifted_mean(previous_mean: Any, shift: int, horizon: int) -> torch.Tensor:
    """Warm start: the previous mean advanced by the ticks between the two start states.

    The tail the previous plan did not cover starts at 0 (no preference).
    """
    mean = np.zeros(horizon, dtype=np.float32)
    if previous_mean is not None:
        prev = np.asarray(previous_mean, dtype=np.float32).reshape(-1)
        keep = min(prev.shape[0] - shift, horizon)
        if keep > 0:
            mean[:keep] = prev[shift:shift + keep]
    return torch.from_numpy(mean)


def _cem(state: torch.Tensor, pending: torch.Tensor, mean: torch.Tensor, noise: torch.Tensor,
         policy_noise: torch.Tensor, model: DynamicsModel, nets: _Nets, cfg: PlannerConfig,
         task: TaskConfig) -> tuple[torch.Tensor, ...]:
    """The whole decision on tensors, all randomness drawn beforehand (so it compiles).

    ``noise`` [I, H, P - n_pi] and ``policy_noise`` [H, n_pi] are standard normal.
    Returns (best actions [H], start state [4], final mean [H], best G, mean elite G).
    """
    iterations, horizon, n_cem = noise.shape
    n_pi = policy_noise.shape[1]
    discounts = cfg.gamma ** torch.arange(horizon, dtype=torch.float32)
    gamma_h = cfg.gamma ** horizon

    # (1) d-step: the state the new plan starts from
    start = predict_start_state(state, pending, model)

    # (2) CEM; rows [:n_pi] are pi's share (fixed after iteration 1), [n_pi:] Gaussian
    std = torch.full_like(mean, cfg.init_std)
    policy_noise = policy_noise * cfg.policy_noise_std
    if n_pi:
        policy_noise[:, 0] = 0.0              # one pure-pi rollout: G(plan) >= G(pi)
    best_returns, best_actions = [], []
    for it in range(iterations):
        cem_actions = torch.addcmul(mean.unsqueeze(1), std.unsqueeze(1), noise[it]) \
            .clamp_(-1.0, 1.0)
        if it == 0 and n_pi:
            actions, returns = _rollout_with_policy(start, cem_actions, policy_noise, model,
                                                    nets, discounts, gamma_h, task)
        elif it == 0:
            actions = cem_actions
            returns = _rollout(start, cem_actions, model, nets, discounts, gamma_h, task)
        else:                                 # pi's share is unchanged: not re-scored
            actions = torch.cat((actions[:, :n_pi], cem_actions), 1)
            returns = torch.cat((returns[:n_pi], _rollout(start, cem_actions, model, nets,
                                                          discounts, gamma_h, task)))
        elite_returns, elite_idx = torch.topk(returns, cfg.elites)      # sorted, best first
        elite_actions = actions.index_select(1, elite_idx)              # [H, K]
        weights = torch.softmax(elite_returns * cfg.temperature, 0)
        mean = elite_actions @ weights
        std = ((elite_actions - mean.unsqueeze(1)).square_() @ weights).sqrt_() \
            .clamp_min_(cfg.min_std)
        best_returns.append(elite_returns[0])
        best_actions.append(elite_actions[:, 0])
        if n_cem == 0:
            break                             # nothing left to re-draw
    best_return, best = torch.stack(best_returns).max(0)
    best_sequence = torch.stack(best_actions).index_select(0, best.unsqueeze(0))[0]
    return best_sequence, start, mean, best_return, elite_returns.mean()


def _decide(*args: Any) -> torch.Tensor:
    """``_cem`` with its outputs in one vector [H | 4 | H | best G, elite G]: the kernel a
    planner runs. The Python around a plan runs on caches the networks have just flushed
    (each numpy / torch call there cost 10 to 70 us instead of 1 to 5), so what it does
    with the result is kept to one conversion."""
    best, start, mean, best_return, elite_return = _cem(*args)
    return torch.cat((best, start, mean, torch.stack((best_return, elite_return))))


def _checked(name: str, value: Any, size: int | None) -> np.ndarray:
    """``value`` as float32 [size] ([d] for any d when ``size`` is None), all finite."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    array = np.asarray(value, dtype=np.float32)
    if array.ndim != 1 or (size is not None and array.shape[0] != size):
        expected = "(d,)" if size is None else f"({size},)"
        raise InvalidInput(f"{name} has shape {array.shape}: expected {expected}")
    if not np.isfinite(array).all():
        require_finite(name, array)           # raises, naming the entries
    return array


def _require_scored(best_return: float, actions: np.ndarray, start: np.ndarray) -> None:
    """Refuse a plan no rollout really scored: when every candidate scored NaN / inf (they
    all became DIVERGED_RETURN), CEM's "best" is a random sample; with NaN networks it is
    every time, and those are +-V_max plans. No plan is better: the executor plays 0 V."""
    if not math.isfinite(best_return) or best_return <= DIVERGED_RETURN:
        raise InvalidInput(f"plan refused: best predicted return = {best_return!r}, every "
                           "candidate's rollout diverged or scored NaN (non-finite model or "
                           f"networks? predicted start state {start.tolist()})")
    if not np.isfinite(actions).all():
        raise InvalidInput(f"plan refused: actions {actions.tolist()} are not finite "
                           "(a NaN policy)")


def plan(state: Any, pending_actions: Any, model: DynamicsModel, actor: Actor,
         critic1: Critic, critic2: Critic, cfg: PlannerConfig, task: TaskConfig,
         generator: torch.Generator, warm_start_mean: Any = None,
         shift: int | None = None, kernel: Callable[..., Any] = _decide) -> PlanResult:
    """One RT-HCP decision (call under ``torch.inference_mode``; ``HybridPlanner`` does).

    ``state`` [4] is s_k, ``pending_actions`` [d] the actions the buffer will play at ticks
    k..k+d-1. ``warm_start_mean`` is the previous plan's ``mean`` (unshifted); it is used
    when ``cfg.warm_start`` and advanced by ``shift`` ticks, by default max(d, 1): with
    d-step MPC consecutive plans start d ticks apart (1 when plans are made every tick).
    NaN/inf in ``state`` or ``pending_actions`` raise InvalidInput naming the argument, and
    so does a plan whose best score is not a real return (``_require_scored``).
    """
    state_t = torch.from_numpy(_checked("state", state, 4))
    pending_t = torch.from_numpy(_checked("pending_actions", pending_actions, None))
    shift = max(pending_t.shape[0], 1) if shift is None else shift
    horizon = cfg.horizon
    mean = shifted_mean(warm_start_mean if cfg.warm_start else None, shift, horizon)
    n_pi = cfg.policy_samples
    n_cem = cfg.population - n_pi
    iterations = cfg.iterations if n_cem else 1
    split = iterations * horizon * n_cem
    draws = torch.randn(split + horizon * n_pi, generator=generator)
    noise = draws[:split].view(iterations, horizon, n_cem)
    policy_noise = draws[split:].view(horizon, n_pi)
    nets = _Nets(actor, critic1, critic2, cfg.dtype == "bfloat16")
    out = kernel(state_t, pending_t, mean, noise, policy_noise, model, nets, cfg,
                 task).numpy().astype(np.float64)
    actions, start = out[:horizon], out[horizon:horizon + 4]
    best_return, elite_return = float(out[-2]), float(out[-1])
    _require_scored(best_return, actions, start)
    return PlanResult(actions=actions, start_state=start, mean=out[horizon + 4:-2],
                      predicted_return=best_return, elite_return=elite_return)


def compiled_kernel() -> Callable[..., Any]:
    """``_decide`` through torch.compile (the default; needs a C++ compiler).

    Inductor fuses the model's element-wise ops and, with its C++ wrapper, launches the
    ~600 kernels of a plan without a Python call each. Parameters stay graph inputs (no
    freezing), so in-place TD3 / model updates are seen by the next plan, and networks
    swapped for new objects of the same shapes reuse the compiled graph. Compiling takes
    about a minute per shape (d), seconds from Inductor's on-disk cache, paid on the first
    plan (``HybridPlanner.warmup``).
    """
    return torch.compile(_decide, dynamic=False, options={"cpp_wrapper": True})


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bf16 natively (oneDNN's own check; False if unknown)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


class HybridPlanner:
    """The stateful planner the ROS planner node and the headless runner share.

    Keeps the warm-start mean and the sampling generator between decisions; networks are
    swapped between decisions with ``set_networks`` (a refit never lands mid-plan).
    """

    def __init__(self, model: DynamicsModel, agent: Any, cfg: PlannerConfig,
                 task: TaskConfig, seed: int) -> None:
        #: why torch.compile was given up (the planner then runs eagerly), None otherwise
        self.compile_error: str | None = None
        self.cfg = cfg
        self.task = task
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.model = model
        self.agent = agent
        self._previous_mean: np.ndarray | None = None
        self._previous_start_tick: int | None = None
        # compiled lazily: the first plan for each number of pending actions d compiles
        self._kernel = compiled_kernel() if cfg.torch_compile else _decide
        if cfg.dtype == "bfloat16" and not native_bfloat16():
            log.warning("planner.dtype bfloat16 on a CPU without native bf16 (no AVX512-BF16 "
                        "or AMX): torch emulates it, about 10 times slower than float32 "
                        "(BENCHMARKS.md, AMD EPYC); use float32 here")

    def warmup(self, pending_steps: int) -> None:
        """One throw-away plan with d = ``pending_steps`` (with ``cfg.torch_compile`` this is
        where compilation is paid, before any control loop); the generator and the warm
        start are restored, so results do not depend on whether it ran."""
        generator_state = self.generator.get_state()
        self.plan(np.zeros(4), np.zeros(pending_steps))
        self.generator.set_state(generator_state)
        self.reset()

    def set_networks(self, model: DynamicsModel, agent: Any) -> None:
        """Plan with new model / agent weights from the next decision on."""
        self.model = model
        self.agent = agent

    def reset(self) -> None:
        """Forget the warm start (a new episode: the previous plan says nothing about it)."""
        self._previous_mean = None
        self._previous_start_tick = None

    def plan(self, state: Any, pending_actions: Any,
             start_tick: int | None = None) -> PlanResult:
        """Plan from s_k with the d actions pending; NaN/inf is refused before any work.

        ``start_tick`` (k + d) aligns the warm start with the previous plan's: after a late
        plan consecutive plans start more than d ticks apart. Without it the shift is d.
        """
        with torch_threads(self.cfg.threads):
            result = self._plan(state, pending_actions,
                                warm_start_shift(start_tick, self._previous_start_tick))
        self._previous_mean = result.mean
        self._previous_start_tick = None if start_tick is None else int(start_tick)
        return result

    @property
    def compiled(self) -> bool:
        return self._kernel is not _decide

    def _plan(self, state: Any, pending_actions: Any, shift: int | None) -> PlanResult:
        generator_state = self.generator.get_state()
        try:
            with torch.inference_mode():
                return plan(state, pending_actions, self.model, self.agent.actor,
                            self.agent.critic1, self.agent.critic2, self.cfg, self.task,
                            self.generator, warm_start_mean=self._previous_mean,
                            shift=shift, kernel=self._kernel)
        except InvalidInput:
            raise
        except Exception as err:    # noqa: BLE001 - any compiler failure: plan eagerly
            if not self.compiled:
                raise
            self.compile_error = f"{type(err).__name__}: {str(err).strip()[:500]}"
            log.warning("torch.compile of the planner failed, planning eagerly (about "
                        "twice as slow; set planner.torch_compile: false to skip the "
                        "attempt): %s", self.compile_error)
            self._kernel = _decide
            self.generator.set_state(generator_state)
            return self._plan(state, pending_actions, shift)
