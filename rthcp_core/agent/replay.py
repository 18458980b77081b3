"""Ring-buffer replay memory for real (D_real) and imagined (D_im) transitions.

One class serves both: the real buffer also feeds the dynamics-model fit (``arrays()`` in
insertion order), the imagined one is filled a whole rollout batch at a time
(``add_batch``). Storage is float64 numpy so the model sees the measurements as recorded;
``sample`` hands TD3 float32 torch tensors. Every transition is checked before it is
written, so a NaN never enters and one bad row of a batch writes nothing.

``terminated`` means a true terminal state (the rotor limit), never a time-limit
truncation: bootstrapping must continue through truncation, so it is stored as
``not_done = 1`` there.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rthcp_core.validation import InvalidInput, require_finite

_FLOAT_FIELDS = ("state", "action", "reward", "next_state")
_FIELDS = _FLOAT_FIELDS + ("terminated", "episode_id")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _to_numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


class ReplayBuffer:
    """Fixed-capacity ring of (s, a, r, s', terminated, episode_id); the oldest is overwritten."""

    def __init__(self, capacity: int, state_dim: int = 4) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) \
                or capacity <= 0:
            raise InvalidInput(f"capacity = {capacity!r}: must be a positive integer")
        if isinstance(state_dim, bool) or not isinstance(state_dim, (int, np.integer)) \
                or state_dim <= 0:
            raise InvalidInput(f"state_dim = {state_dim!r}: must be a positive integer")
        self.capacity = int(capacity)
        self.state_dim = int(state_dim)
        self._state = np.zeros((self.capacity, self.state_dim))
        self._action = np.zeros(self.capacity)
        self._reward = np.zeros(self.capacity)
        self._next_state = np.zeros((self.capacity, self.state_dim))
        self._terminated = np.zeros(self.capacity, dtype=bool)
        self._episode_id = np.zeros(self.capacity, dtype=np.int64)
        self._next = 0   # slot the next transition is written to
        self._size = 0

    def __len__(self) -> int:
        return self._size

    # ------------------------------------------------------------------ writing

    def add(self, state, action, reward, next_state, terminated: bool, episode_id: int) -> None:
        """Store one transition (refused whole if any field is malformed or non-finite)."""
        self.add_batch(_to_numpy(state)[None], _to_numpy(action).reshape(1),
                       _to_numpy(reward).reshape(1), _to_numpy(next_state)[None],
                       _to_numpy(terminated).reshape(1), _to_numpy(episode_id).reshape(1))

    def add_batch(self, states, actions, rewards, next_states, terminated, episode_ids) -> None:
        """Store N transitions at once (imagined rollouts); validated before anything is written.

        ``actions``/``rewards`` may be (N,) or (N, 1); ``terminated``/``episode_ids`` (N,) or a
        scalar broadcast to all rows. Inputs may be numpy arrays or torch tensors.
        """
        batch = self._validated(states, actions, rewards, next_states, terminated, episode_ids)
        n = batch["state"].shape[0]
        if n == 0:
            return
        if n > self.capacity:   # only the newest `capacity` rows would survive anyway
            batch = {key: value[n - self.capacity:] for key, value in batch.items()}
            n = self.capacity
        slots = (self._next + np.arange(n)) % self.capacity
        self._state[slots] = batch["state"]
        self._action[slots] = batch["action"]
        self._reward[slots] = batch["reward"]
        self._next_state[slots] = batch["next_state"]
        self._terminated[slots] = batch["terminated"]
        self._episode_id[slots] = batch["episode_id"]
        self._next = int((self._next + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)

    def _validated(self, states, actions, rewards, next_states, terminated,
                   episode_ids) -> dict[str, np.ndarray]:
        states = _to_numpy(states).astype(float, copy=False)
        next_states = _to_numpy(next_states).astype(float, copy=False)
        for name, value in (("state", states), ("next_state", next_states)):
            if value.ndim != 2 or value.shape[1] != self.state_dim:
                raise InvalidInput(f"{name} has shape {value.shape}: expected "
                                   f"(N, {self.state_dim})")
        n = states.shape[0]
        if next_states.shape[0] != n:
            raise InvalidInput(f"next_state has {next_states.shape[0]} rows, state has {n}")
        columns = {}
        for name, value in (("action", actions), ("reward", rewards)):
            value = _to_numpy(value).astype(float, copy=False)
            if value.shape not in ((n,), (n, 1)):
                raise InvalidInput(f"{name} has shape {value.shape}: expected ({n},) or ({n}, 1)")
            columns[name] = value.reshape(n)
        for name, value in (("state", states), ("action", columns["action"]),
                            ("reward", columns["reward"]), ("next_state", next_states)):
            require_finite(name, value)
            # stored float64, trained on float32: 1e39 is finite here and inf there, and
            # one such row broke every later model fit while it stayed in the buffer
            beyond = np.argwhere(np.abs(value) > _FLOAT32_MAX)
            if beyond.size:
                at = tuple(int(i) for i in beyond[0])
                raise InvalidInput(f"{name}[{', '.join(map(str, at))}] = {float(value[at])!r}: "
                                   f"beyond float32 range (+-{_FLOAT32_MAX:.4g}), which the "
                                   "networks are trained in")
        if np.any(np.abs(columns["action"]) > 1.0):
            bad = np.flatnonzero(np.abs(columns["action"]) > 1.0)[:8]
            raise InvalidInput(f"action outside the normalised range [-1, 1] at {bad.tolist()}: "
                               f"{columns['action'][bad].tolist()}")
        done = _to_numpy(terminated)
        if done.dtype != bool:
            raise InvalidInput(f"terminated has dtype {done.dtype}: must be bool")
        ids = _to_numpy(episode_ids)
        if not np.issubdtype(ids.dtype, np.integer):
            raise InvalidInput(f"episode_id has dtype {ids.dtype}: must be an integer")
        try:
            done = np.broadcast_to(done.reshape(-1) if done.ndim else done, (n,))
            ids = np.broadcast_to(ids.reshape(-1) if ids.ndim else ids, (n,))
        except ValueError:
            raise InvalidInput(f"terminated {done.shape} / episode_id {ids.shape}: expected "
                               f"({n},) or a scalar") from None
        return {"state": states, "action": columns["action"], "reward": columns["reward"],
                "next_state": next_states, "terminated": done, "episode_id": ids}

    # ------------------------------------------------------------------ reading

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """Uniform sample with replacement, as float32 tensors for TD3 (``not_done`` = 1 - term)."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
                or batch_size <= 0:
            raise InvalidInput(f"batch_size = {batch_size!r}: must be a positive integer")
        if self._size == 0:
            raise InvalidInput("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self._size, size=batch_size)

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))

        return {"state": tensor(self._state[idx]),
                "action": tensor(self._action[idx, None]),
                "reward": tensor(self._reward[idx, None]),
                "next_state": tensor(self._next_state[idx]),
                "not_done": tensor(~self._terminated[idx, None])}

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the stored transitions, oldest first even after the ring has wrapped."""
        if self._size < self.capacity:
            order = np.arange(self._size)
        else:
            order = (self._next + np.arange(self.capacity)) % self.capacity
        return {name: getattr(self, f"_{name}")[order].copy() for name in _FIELDS}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Plain numpy arrays in storage order, so a resumed run samples exactly as before."""
        stored = {name: getattr(self, f"_{name}")[:self._size].copy() for name in _FIELDS}
        return {"capacity": self.capacity, "state_dim": self.state_dim, "next": self._next,
                "size": self._size, **stored}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict``; refused (buffer unchanged) if it does not fit this buffer."""
        missing = sorted({"capacity", "state_dim", "next", "size", *_FIELDS} - set(state))
        if missing:
            raise InvalidInput(f"replay state_dict lacks {missing}")
        if int(state["capacity"]) != self.capacity or int(state["state_dim"]) != self.state_dim:
            raise InvalidInput(f"replay state_dict is for capacity {state['capacity']}, state_dim "
                               f"{state['state_dim']}; this buffer has {self.capacity}, "
                               f"{self.state_dim}")
        size, nxt = int(state["size"]), int(state["next"])
        if not 0 <= size <= self.capacity or not 0 <= nxt < self.capacity \
                or (size < self.capacity and nxt != size % self.capacity):
            raise InvalidInput(f"replay state_dict has inconsistent size {size} / next {nxt}")
        batch = self._validated(*(np.asarray(state[name]) for name in _FIELDS))
        if batch["state"].shape[0] != size:
            raise InvalidInput(f"replay state_dict holds {batch['state'].shape[0]} rows, "
                               f"size says {size}")
        for name in _FIELDS:
            getattr(self, f"_{name}")[:size] = batch[name]
        self._size, self._next = size, nxt
