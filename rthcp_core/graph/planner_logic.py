"""The planner node's bookkeeping without ROS: when to decide, which actions are still
pending, whether a finished plan may be published, and the networks a checkpoint holds.

``DecisionSchedule`` is also the headless runner's, so both decide on the same ticks.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from rthcp_core.graph.action_buffer import ActionBuffer
from rthcp_core.graph.ticks import EpisodeStarts, StampTicks
from rthcp_core.validation import InvalidInput


class DecisionSchedule:
    """When the planner decides: every d ticks, one inference at a time.

    ``on_state`` says whether the state of this tick starts a decision; a decision due while
    the previous inference still runs is taken on the first tick after it finished (late).
    Ticks skipped by an outage delay a decision without making it late.
    """

    def __init__(self, delay_steps: int) -> None:
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 1:
            raise InvalidInput(f"delay_steps = {delay_steps!r}: must be an integer >= 1")
        self.delay_steps = delay_steps
        self.tick = -1
        self.next_decision = 0
        self.busy = False
        self.decisions = 0
        self.late = 0                  # decisions taken after their scheduled tick
        self._due_while_busy = False

    def on_state(self, active: bool = True, tick: int | None = None) -> bool:
        """``tick``: the state's tick (``StampTicks.advance``); None counts one more."""
        self.tick = self.tick + 1 if tick is None else tick
        if not active:
            # nothing is due while inactive (between episodes): the first decision after it
            # is on time, not late
            self.next_decision = max(self.next_decision, self.tick + 1)
            self._due_while_busy = False
            return False
        if self.tick < self.next_decision:
            return False
        if self.busy:
            self._due_while_busy = True
            return False
        self.late += self._due_while_busy
        self._due_while_busy = False
        self.busy = True
        self.decisions += 1
        self.next_decision = self.tick + self.delay_steps
        return True

    def restart(self, tick: int) -> None:
        """A new episode: its first decision is due at ``tick``, not on the old d-grid. A
        decision the previous episode left due while busy is forgotten: back-to-back
        episodes (sim) have no inactive tick between that would forget it, and it made the
        new start's on-time decision count late."""
        self.next_decision = tick
        self._due_while_busy = False

    def done(self) -> None:
        """The inference in flight finished (published or failed)."""
        self.busy = False


@dataclass(frozen=True)
class DecisionJob:
    """A decision to take: from the state at ``tick``, within episode ``generation``."""

    tick: int
    generation: int


class PlannerLogic:
    """The planner node's bookkeeping without ROS or torch: which states start a decision,
    the mirror of what the executor plays, and episode starts.

    Ticks follow the stamps (``StampTicks.advance``) as in ``ExecutorLogic``, so both skip
    the same ticks. The mirror ``ActionBuffer`` holds the plans published, with the
    executor's fallback, so ``pending(k)`` is what the executor plays at k ... k+d-1. At an
    episode start the mirror is cleared (the executor drops the previous episode's actions
    and plays the fallback for d ticks) and a decision is due at the start state, as in the
    headless runner. A decision from the previous episode's states is stale: ``pending``
    returns None for it and ``record_plan`` refuses it, so it is never published.
    ``on_state`` / ``on_episode`` run in the ROS callback, ``pending`` / ``record_plan`` in
    the worker; one lock keeps an episode start and a plan's recording apart.
    """

    def __init__(self, delay_steps: int, period_s: float, fallback_action: float = 0.0) -> None:
        self.delay_steps = delay_steps
        self.stamps = StampTicks(period_s)
        self.episodes = EpisodeStarts(self.stamps)
        self.schedule = DecisionSchedule(delay_steps)
        self.mirror = ActionBuffer(fallback_action=fallback_action)
        self.generation = 0            # episode starts applied; each decision belongs to one
        self.stale_decisions = 0       # taken before an episode start: not published
        self._start_due: int | None = None   # a late start record's start tick, still newest
        self._lock = threading.Lock()

    @property
    def in_episode(self) -> bool:
        return self.episodes.in_episode

    @property
    def tick(self) -> int:
        newest = self.stamps.newest
        return -1 if newest is None else newest[1]

    def on_state(self, stamp_ns: int) -> DecisionJob | None:
        """Count the state's tick; the decision to take from it, if one starts now (the
        caller holds it until the worker calls ``schedule.done()``)."""
        with self._lock:
            tick = self.stamps.advance(stamp_ns)
            if self.episodes.on_tick(stamp_ns, tick):
                self._begin_episode(tick)
            decide = self.schedule.on_state(self.episodes.in_episode, tick)
            self.mirror.pop(tick)
            return DecisionJob(tick, self.generation) if decide else None

    def on_episode(self, event: Any) -> bool:
        """An ``rthcp_core.messages.EpisodeEvent``; False when it was a duplicate or older.

        A start record that comes after its start state (the state's callback ran first)
        makes the decision at that state due: ``decide_at_late_start`` hands it out while
        that state is still the newest, as the runner decides at an episode's first state;
        otherwise the next state decides."""
        with self._lock:
            applied, start_tick = self.episodes.on_event(event)
            newest = start_tick is not None and start_tick == self.tick
            self._start_due = start_tick if newest else None
            if start_tick is not None:
                self._begin_episode(start_tick if newest else self.tick + 1)
            return applied

    def decide_at_late_start(self) -> DecisionJob | None:
        """The decision from the newest state, when a late start record (``on_episode``)
        made it due and no inference is running; None otherwise (the next state decides).
        The caller plans it from that state, as for ``on_state``'s jobs."""
        with self._lock:
            tick, self._start_due = self._start_due, None
            if tick is None or tick != self.tick:      # none due, or a newer state came
                return None
            decide = self.schedule.on_state(self.episodes.in_episode, tick)
            return DecisionJob(tick, self.generation) if decide else None

    def _begin_episode(self, decide_at: int) -> None:
        self.mirror.reset(clear_stats=False)
        self.schedule.restart(decide_at)
        self.generation += 1

    def pending(self, job: DecisionJob) -> list[float] | None:
        """The d actions the executor plays at job.tick ...; None for a stale decision."""
        with self._lock:
            if job.generation != self.generation:
                self.stale_decisions += 1
                return None
            return self.mirror.pending(job.tick, self.delay_steps)

    def record_plan(self, job: DecisionJob, actions: Sequence[float]) -> bool:
        """Mirror a plan before it is published; False (do not publish) when an episode
        started while it was computed."""
        with self._lock:
            if job.generation != self.generation:
                self.stale_decisions += 1
                return False
            self.mirror.submit(job.tick, job.tick + self.delay_steps, actions,
                               current_tick=self.tick + 1)
            return True


def networks_from_payload(payload: Mapping[str, Any], expected: Any = None
                          ) -> tuple[Any, Any, dict]:
    """(model, agent, meta) rebuilt from a learner checkpoint payload, for the planner.

    The architecture comes from the payload's own config. With ``expected`` (the planner's
    RunConfig) a checkpoint trained under another configuration is refused, ConfigError
    naming each field and both values (schedule.WEIGHTS_DEPEND_ON: algorithm, period,
    voltage range, physics, model and network sizes: a TD3 baseline's unfitted model, or
    one trained for 0.01 s, is no model to plan with here). Non-finite weights (a diverged
    learner: every plan would be a random +-V_max sample) and malformed parts raise
    InvalidInput naming them.
    """
    from rthcp_core.agent.model import make_model
    from rthcp_core.agent.schedule import require_same_networks
    from rthcp_core.agent.td3 import TD3Agent
    from rthcp_core.config import RunConfig, from_dict
    from rthcp_core.storage.checkpoint import require_finite_tensors

    def require_mapping(key: str) -> None:
        if key not in payload:
            raise InvalidInput(f"checkpoint payload lacks {key!r} (has {sorted(payload)})")
        if not isinstance(payload[key], Mapping):
            raise InvalidInput(f"checkpoint payload[{key!r}] is a "
                               f"{type(payload[key]).__name__}: expected a mapping")

    require_mapping("config")
    require_mapping("meta")
    config = from_dict(RunConfig, dict(payload["config"]), "checkpoint config")
    if expected is not None:
        require_same_networks(dict(payload["config"]), expected, "the checkpoint")
    if config.algorithm in ("rtpets", "rttdmpc"):
        # the method's own learner checks and loads its entries (no replay: a planner
        # plans, it does not learn)
        from rthcp_core.agent.methods import make_learner
        learner = make_learner(config, capacity=1)
        try:
            meta = learner.load_payload(dict(payload), with_replay=False)
        except (RuntimeError, KeyError, TypeError, ValueError) as err:
            raise InvalidInput(f"checkpoint networks do not load: {type(err).__name__}: "
                               f"{str(err)[:300]}") from None
        return learner.model, learner.agent, dict(meta)
    require_mapping("model")
    require_mapping("agent")
    require_finite_tensors("checkpoint model", payload["model"])
    require_finite_tensors("checkpoint agent", payload["agent"])
    model = make_model(config.model, config.physics, config.task)
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        raise InvalidInput(f"checkpoint model weights do not fit: {err}") from None
    model.eval()
    agent = TD3Agent(config.td3, config.seed)
    try:
        agent.load_state_dict(payload["agent"])
    except InvalidInput:
        raise
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as err:
        raise InvalidInput(f"checkpoint agent state does not load: {type(err).__name__}: "
                           f"{str(err)[:300]}") from None
    return model, agent, dict(payload["meta"])
