"""The RT-HCP learning schedule (paper Sec. IV-B), independent of where the data comes from.

``Learner`` owns the replay buffers, the dynamics model and the TD3 agent, and decides when
to update what. The headless runner feeds it transitions tick by tick; the ROS learner node
feeds it transitions read from recorded bags. Both call the same three hooks:

* ``after_step``      - online TD3 updates on real data (the paper's "every decision" update);
* ``between_episodes`` - every N steps refit the model on D_real, then refine pi on imagined
  rollouts in D_im (offline: done while the robot is reset, never mid-episode);
* ``checkpoint_payload`` / ``load_payload`` - everything needed to resume.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from rthcp_core.agent.model import FitDiverged, fit_model, make_model
from rthcp_core.agent.replay import ReplayBuffer
from rthcp_core.agent.td3 import TD3Agent
from rthcp_core.config import ConfigError, RunConfig, to_dict
from rthcp_core.storage.checkpoint import require_finite_tensors
from rthcp_core.system import task as task_fn
from rthcp_core.validation import InvalidInput

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "rthcp-learner-1"


@dataclass
class LearnerStats:
    """Counters the runner prints and the ROS learner publishes on /diagnostics."""

    real_transitions: int = 0             # in D_real now (stops growing at its capacity)
    observed_transitions: int = 0         # ever observed: a recording-fed learner's step
    refused_transitions: int = 0          # recorded ones D_real refused (learn_recorded)
    imagined_transitions: int = 0
    td3_updates: int = 0
    tdmpc_updates: int = 0                # RT-TDMPC: model, value and policy steps
    refused_updates: int = 0              # RT-TDMPC steps refused (non-finite): weights kept
    model_fits: int = 0
    failed_model_fits: int = 0            # refits refused (non-finite loss): old model kept
    imagination_rounds: int = 0
    last_critic_loss: float = float("nan")
    last_actor_loss: float = float("nan")
    last_model_loss: float = float("nan")   # last fit's final multi-step loss (normalised)
    update_seconds: float = 0.0
    version: int = 0                      # bumps whenever the planning networks change


#: LearnerStats fields a checkpoint carries; the data sizes are re-read from the buffers
_RESUMED_STATS = ("td3_updates", "tdmpc_updates", "refused_updates", "model_fits",
                  "failed_model_fits", "imagination_rounds", "last_critic_loss", "last_actor_loss", "last_model_loss", "update_seconds")


#: config fields a checkpoint's weights depend on (a dotted name covers its whole section):
#: under another value the model predicts for another robot, period or voltage range, the
#: critics value another task or discount, the networks do not even load (sizes), or they
#: were never trained for this algorithm (a TD3 baseline has an unfitted model). Episode
#: length, reset noise, the success threshold, learning rates and the schedule are not:
#: the weights mean the same under those.
WEIGHTS_DEPEND_ON = ("algorithm", "task.period_s", "task.max_voltage_v", "task.rotor_limit_cos",
                     "task.velocity_estimate",
                     "physics", "model.kind", "model.hidden_units", "model.hidden_layers",
                     "model.prior_substeps", "td3.hidden_sizes", "td3.gamma",
                     "pets.members", "pets.hidden_units", "pets.hidden_layers",
                     "tdmpc.latent_dim", "tdmpc.encoder_hidden", "tdmpc.mlp_hidden",
                     "tdmpc.gamma")


def flat_config(tree: Any, prefix: str = "") -> dict[str, Any]:
    """A nested config dict as {'section.field': value}."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(flat_config(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def require_same_networks(saved_config: Any, config: RunConfig, where: str) -> None:
    """Refuse a checkpoint whose config differs from ``config`` in a ``WEIGHTS_DEPEND_ON``
    field, with a ConfigError naming each such field and both values. Fields only one side
    has (older or newer code) are not compared."""
    if not isinstance(saved_config, dict):
        raise ConfigError(f"{where}: its config is a {type(saved_config).__name__}, not a "
                          "mapping: not a learner checkpoint")
    shown = config_differences(
        saved_config, config,
        lambda key: any(key == f or key.startswith(f + ".") for f in WEIGHTS_DEPEND_ON))
    if shown:
        raise ConfigError(f"{where} was trained under another configuration: {shown}; "
                          "its weights mean nothing (or do not fit) here. Use the run "
                          "config it was trained with, or another checkpoint directory")


def config_differences(saved_config: dict, config: RunConfig, compared: Callable[[str], bool],
                       ignore: tuple[str, ...] = (), shown: int = 5) -> str:
    """The fields ``compared`` selects whose values differ between a checkpoint's config and
    ``config``, as "key = saved there, wanted here; ..." ("" when none differ). Keys only one
    side has are fields older or newer code did not know: not compared."""
    saved, wanted = flat_config(saved_config), flat_config(to_dict(config))
    differ = sorted(key for key in saved.keys() & wanted.keys()
                    if key not in ignore and compared(key) and saved[key] != wanted[key])
    text = "; ".join(f"{key} = {saved[key]!r} there, {wanted[key]!r} here"
                     for key in differ[:shown])
    return text + (f" (and {len(differ) - shown} more)" if len(differ) > shown else "")


def _due(step: int, last_step: int, every: int) -> bool:
    """Never done yet (last_step < 0), or ``every`` steps have passed since it was."""
    return last_step < 0 or step - last_step >= every


class LearnerCore:
    """What the learner of every method shares: the real data D_real, the counters, the
    random streams, the recorded-data path and the checkpoint envelope.

    A method's learner sets ``model`` and ``agent`` (the networks its controller plans
    with; either may be None), overrides the schedule hooks ``after_step`` and
    ``between_episodes``, and says what its checkpoint holds beyond the envelope
    (``_network_states`` / ``_load_network_states``, ``_schedule_meta``).
    """

    #: the checkpoint format this learner writes and reads
    FORMAT = ""

    def __init__(self, config: RunConfig, capacity: int | None = None):
        self.config = config
        seed = config.seed
        self.rng = np.random.default_rng(seed + 1)
        self.generator = torch.Generator().manual_seed(seed + 2)
        torch.manual_seed(seed)
        self.capacity = capacity or max(config.schedule.total_steps + 1000, 10_000)
        self.real = ReplayBuffer(self.capacity)
        self.stats = LearnerStats()
        self.model: Any = None
        self.agent: Any = None

    # ------------------------------------------------------------------ data
    def observe(self, state, action: float, reward: float, next_state, terminated: bool,
                episode_id: int) -> None:
        self.real.add(state, action, reward, next_state, terminated, episode_id)
        self.stats.real_transitions = len(self.real)
        self.stats.observed_transitions += 1

    def learn_recorded(self, transitions, learn: bool) -> bool:
        """Recorded transitions of one episode, in order (the ROS learner's path).

        With ``learn`` the schedule runs as though they had just happened: TD3 after each,
        refit and imagination after the episode. Without, they only refill D_real (splits a
        resumed learner had already learned from). The step is the count of transitions
        ever observed, not D_real's length, which stops at the buffer's capacity and would
        stop the schedule with it. Returns whether the planning networks changed. A transition
        D_real refuses (InvalidInput: a value beyond float32) is counted and logged, and the
        rest of the episode is still learned from.
        """
        for t in transitions:
            try:
                self.observe(t.state, t.action, t.reward, t.next_state, t.terminated,
                             t.episode_id)
            except InvalidInput as err:
                self.stats.refused_transitions += 1
                log.warning("recorded transition refused (%d so far): %s",
                            self.stats.refused_transitions, err)
                continue
            if learn:
                self.after_step(self.stats.observed_transitions)
        return learn and self.between_episodes(self.stats.observed_transitions)

    def exploration_std(self, step: int) -> float:
        """The std of the noise on executed actions at ``step`` (0: the method explores
        through its planner's sampling)."""
        return 0.0

    # ------------------------------------------------------------------ schedule hooks
    def after_step(self, step: int) -> int:
        """Updates after one environment step; returns how many were done."""
        return 0

    def between_episodes(self, step: int) -> bool:
        """Work while the robot is reset; True if the planning networks changed."""
        return False

    # ------------------------------------------------------------------ checkpoints
    def _network_states(self) -> dict:
        """The checkpoint's network entries (state dicts), refused when not finite."""
        raise NotImplementedError

    def _load_network_states(self, payload: dict) -> None:
        """Load what ``_network_states`` wrote, after checking it."""
        raise NotImplementedError

    def _schedule_meta(self) -> dict:
        """Where the schedule stands, beyond the step (the meta entry)."""
        return {}

    def _load_schedule_meta(self, meta: dict) -> None:
        pass

    def checkpoint_payload(self, step: int, episode: int) -> dict:
        """Everything to resume; InvalidInput naming the tensor if a weight is not finite
        (a diverged update): such a checkpoint must never be written or announced."""
        return {
            "format": self.FORMAT,
            "config": to_dict(self.config),
            **self._network_states(),
            "replay": self.real.state_dict(),
            # batch sampling and imagination noise go on where they stopped
            "random": {"rng": self.rng.bit_generator.state,
                       "generator": self.generator.get_state()},
            "meta": {"step": int(step), "episode": int(episode),
                     "version": int(self.stats.version),
                     "algorithm": self.config.algorithm,
                     **self._schedule_meta(),
                     "stats": {name: getattr(self.stats, name) for name in _RESUMED_STATS}},
        }

    @staticmethod
    def _restored(buffer: ReplayBuffer, state: dict) -> ReplayBuffer:
        """A buffer as saved; a run resumed with another total_steps has another capacity.

        A larger buffer gets the transitions oldest first (the ring order the model fit
        relies on); a smaller one would drop data, so the saved capacity is kept instead.
        """
        saved_capacity = int(state.get("capacity", buffer.capacity))
        if saved_capacity >= buffer.capacity:
            restored = ReplayBuffer(saved_capacity)
            restored.load_state_dict(state)
            return restored
        saved = ReplayBuffer(saved_capacity)
        saved.load_state_dict(state)
        data = saved.arrays()
        restored = ReplayBuffer(buffer.capacity)
        restored.add_batch(data["state"], data["action"], data["reward"],
                           data["next_state"], data["terminated"], data["episode_id"])
        return restored

    def load_payload(self, payload: dict, with_replay: bool = True) -> dict:
        """Restore networks (and data); returns the payload's meta. Raises on a mismatch.

        Checked before anything is changed: a checkpoint of another configuration
        (``require_same_networks``: ConfigError naming the fields, so a node exits 2 with
        the reason, not a traceback of weights that do not fit) and non-finite weights
        (InvalidInput naming the tensor).
        """
        if payload.get("format") != self.FORMAT:
            raise ValueError(f"checkpoint format {payload.get('format')!r}: "
                             f"expected {self.FORMAT!r}")
        if not isinstance(payload.get("meta"), dict):
            raise InvalidInput(f"checkpoint payload['meta'] is "
                               f"{type(payload.get('meta')).__name__}: expected a mapping")
        if "config" in payload:
            require_same_networks(payload["config"], self.config, "the checkpoint")
        self._load_network_states(payload)
        meta = payload["meta"]
        if "random" in payload:                      # older checkpoints: none
            self.rng.bit_generator.state = payload["random"]["rng"]
            self.generator.set_state(payload["random"]["generator"])
        if with_replay and "replay" in payload:
            self.real = self._restored(self.real, payload["replay"])
        self._load_schedule_meta(meta)
        self.stats.version = int(meta.get("version", 0))
        for name, value in meta.get("stats", {}).items():   # older checkpoints: none
            if name in _RESUMED_STATS:
                setattr(self.stats, name, type(getattr(self.stats, name))(value))
        self.stats.real_transitions = len(self.real)
        if with_replay:     # the data it was observed with is back (a recording-fed
            # learner observes its recordings again instead)
            self.stats.observed_transitions = int(meta["step"])
        return meta


def require_network_entries(payload: dict, keys: tuple[str, ...]) -> None:
    """Each of ``keys`` a mapping of finite tensors in the payload, else InvalidInput
    naming it."""
    for key in keys:
        if not isinstance(payload.get(key), dict):
            raise InvalidInput(f"checkpoint payload[{key!r}] is "
                               f"{type(payload.get(key)).__name__}: expected a mapping")
        require_finite_tensors(f"checkpoint {key}", payload[key])


class Learner(LearnerCore):
    """RT-HCP (and the TD3 baseline): model + TD3 + buffers + the schedule that trains them."""

    FORMAT = CHECKPOINT_FORMAT

    def __init__(self, config: RunConfig, capacity: int | None = None):
        super().__init__(config, capacity)
        self.imagined = ReplayBuffer(max(self.capacity,
                                         config.schedule.imagination_rollouts
                                         * config.schedule.imagination_horizon * 20))
        self.model = make_model(config.model, config.physics, config.task)
        self.agent = TD3Agent(config.td3, config.seed)
        self._last_fit_step = -1
        self._last_imagination_step = -1

    @property
    def uses_model(self) -> bool:
        return self.config.algorithm == "rthcp"

    def exploration_std(self, step: int) -> float:
        return self.agent.exploration_std(step)

    # ------------------------------------------------------------------ schedule hooks
    def after_step(self, step: int) -> int:
        """TD3 updates on real data once enough is stored; returns how many were done."""
        sched = self.config.schedule
        if len(self.real) < max(sched.learning_starts, self.config.td3.batch_size):
            return 0
        t0 = time.perf_counter()
        for _ in range(sched.updates_per_step):
            self._td3_update(self.real)
        self.stats.update_seconds += time.perf_counter() - t0
        self.stats.version += 1
        return sched.updates_per_step

    def between_episodes(self, step: int) -> bool:
        """Model refit and imagination when due; True if the planning networks changed."""
        if not self.uses_model:
            return False
        sched = self.config.schedule
        changed = False
        if (len(self.real) >= sched.model_fit_first
                and _due(step, self._last_fit_step, sched.model_fit_every)):
            # a refused fit keeps the old model (nothing changed) and is due again next time
            if self.fit_model() is not None:
                self._last_fit_step = step
                changed = True
        if (self._last_fit_step >= 0 and sched.imagination_updates > 0
                and len(self.real) >= sched.learning_starts
                and _due(step, self._last_imagination_step, sched.imagination_every)):
            self.imagine_and_refine()
            self._last_imagination_step = step
            changed = True
        if changed:
            self.stats.version += 1
        return changed

    # ------------------------------------------------------------------ pieces
    def _td3_update(self, buffer: ReplayBuffer) -> None:
        batch = buffer.sample(self.config.td3.batch_size, self.rng)
        losses = self.agent.update(batch)
        self.stats.td3_updates += 1
        self.stats.last_critic_loss = float(losses.get("critic_loss", float("nan")))
        if "actor_loss" in losses:
            self.stats.last_actor_loss = float(losses["actor_loss"])

    def fit_model(self) -> dict | None:
        """Refit the model on D_real; None (counted, logged, the previous weights kept) when
        the fit went non-finite: NaN weights would be checkpointed and planned with."""
        t0 = time.perf_counter()
        data = self.real.arrays()
        try:
            result = fit_model(self.model, data["state"], data["action"], data["next_state"],
                               self.config.model, episode_id=data["episode_id"],
                               generator=self.generator)
        except FitDiverged as err:
            self.stats.failed_model_fits += 1
            self.stats.update_seconds += time.perf_counter() - t0
            log.warning("model refit on %d transitions refused (%d so far), the previous "
                        "model is kept: %s", len(self.real), self.stats.failed_model_fits, err)
            return None
        self.stats.model_fits += 1
        self.stats.last_model_loss = float(result["pred_loss_last"])
        self.stats.update_seconds += time.perf_counter() - t0
        log.info("model refit %d on %d transitions: loss %.4g -> %.4g over %d steps (%.1f s)",
                 self.stats.model_fits, len(self.real), result["pred_loss_first"],
                 result["pred_loss_last"], result["steps"], time.perf_counter() - t0)
        return result

    @torch.no_grad()
    def imagine(self) -> int:
        """Roll pi (with exploration noise) through the model from real start states."""
        sched = self.config.schedule
        task = self.config.task
        n = min(sched.imagination_rollouts, len(self.real))
        if n == 0:
            return 0
        starts = self.real.arrays()["state"][self.rng.integers(0, len(self.real), size=n)]
        state = torch.as_tensor(starts, dtype=torch.float32)
        alive = torch.ones(n, dtype=torch.bool)
        noise_std = self.config.td3.exploration_noise_end
        added = 0
        for _ in range(sched.imagination_horizon):
            action = self.agent.policy(state)
            noise = torch.randn(action.shape, generator=self.generator) * noise_std
            action = (action + noise).clamp(-1.0, 1.0)
            next_state = self.model.step(state, action)
            reward = task_fn.reward(next_state, action)  # R(s_{t+1}, a_t), as the twin pays
            done = task_fn.terminated(next_state, task)
            finite = torch.isfinite(next_state).all(-1)
            keep = alive & finite
            if keep.any():
                idx = keep.nonzero().squeeze(-1)
                self.imagined.add_batch(state[idx].numpy(), action[idx].numpy(),
                                        reward[idx].numpy(), next_state[idx].numpy(),
                                        done[idx].numpy(), np.full(len(idx), -1))
                added += len(idx)
            alive = keep & ~done
            state = torch.where(alive[:, None], next_state, state)
            if not alive.any():
                break
        self.stats.imagined_transitions = len(self.imagined)
        return added

    def imagine_and_refine(self) -> None:
        t0 = time.perf_counter()
        added = self.imagine()
        updates = (self.config.schedule.imagination_updates
                   if len(self.imagined) >= self.config.td3.batch_size else 0)
        for _ in range(updates):
            self._td3_update(self.imagined)
        self.stats.imagination_rounds += 1
        self.stats.update_seconds += time.perf_counter() - t0
        log.info("imagination round %d: +%d transitions, %d updates%s (%.1f s)",
                 self.stats.imagination_rounds, added, updates,
                 "" if updates else f" (D_im holds fewer than a batch, "
                 f"{self.config.td3.batch_size})", time.perf_counter() - t0)

    # ------------------------------------------------------------------ checkpoints
    def _network_states(self) -> dict:
        require_finite_tensors("model", self.model.state_dict())
        require_finite_tensors("agent", self.agent.state_dict())
        return {"model": self.model.state_dict(), "agent": self.agent.state_dict(),
                "imagined": self.imagined.state_dict()}

    def _load_network_states(self, payload: dict) -> None:
        require_network_entries(payload, ("model", "agent"))
        self.model.load_state_dict(payload["model"])
        self.agent.load_state_dict(payload["agent"])

    def _schedule_meta(self) -> dict:
        return {"last_fit_step": int(self._last_fit_step),
                "last_imagination_step": int(self._last_imagination_step)}

    def _load_schedule_meta(self, meta: dict) -> None:
        self._last_fit_step = int(meta.get("last_fit_step", -1))
        self._last_imagination_step = int(meta.get("last_imagination_step", -1))

    def load_payload(self, payload: dict, with_replay: bool = True) -> dict:
        meta = super().load_payload(payload, with_replay)
        if with_replay and "imagined" in payload:          # older checkpoints: none
            self.imagined = self._restored(self.imagined, payload["imagined"])
        self.stats.imagined_transitions = len(self.imagined)
        return meta
