"""ReplayBuffer: ring order, vectorised writes, seeded sampling, guards and checkpoints."""
import numpy as np
import pytest
import torch

from rthcp_core.agent.replay import ReplayBuffer
from rthcp_core.validation import InvalidInput


def _transition(i: int) -> dict:
    """Transition number i, every field derived from i so order can be checked."""
    return {"state": np.full(4, float(i)), "action": (i % 7) / 7.0, "reward": 10.0 * i,
            "next_state": np.full(4, i + 0.5), "terminated": i % 3 == 0, "episode_id": i // 4}


def _fill(buffer: ReplayBuffer, indices) -> None:
    for i in indices:
        buffer.add(**_transition(i))


def _batch(indices) -> tuple:
    rows = [_transition(i) for i in indices]
    return (np.stack([r["state"] for r in rows]), np.array([r["action"] for r in rows]),
            np.array([r["reward"] for r in rows]), np.stack([r["next_state"] for r in rows]),
            np.array([r["terminated"] for r in rows]), np.array([r["episode_id"] for r in rows]))


def test_wrap_around_keeps_newest_in_insertion_order():
    buffer = ReplayBuffer(5)
    _fill(buffer, range(3))
    assert len(buffer) == 3
    np.testing.assert_array_equal(buffer.arrays()["reward"], [0.0, 10.0, 20.0])
    _fill(buffer, range(3, 8))
    assert len(buffer) == 5
    arrays = buffer.arrays()
    np.testing.assert_array_equal(arrays["reward"], 10.0 * np.arange(3, 8))
    np.testing.assert_array_equal(arrays["state"][:, 0], np.arange(3, 8))
    np.testing.assert_array_equal(arrays["next_state"][:, 2], np.arange(3, 8) + 0.5)
    np.testing.assert_array_equal(arrays["terminated"], [i % 3 == 0 for i in range(3, 8)])
    np.testing.assert_array_equal(arrays["episode_id"], [i // 4 for i in range(3, 8)])
    assert arrays["terminated"].dtype == bool and arrays["episode_id"].dtype == np.int64


def test_arrays_are_copies():
    buffer = ReplayBuffer(4)
    _fill(buffer, range(2))
    buffer.arrays()["reward"][:] = -1.0
    np.testing.assert_array_equal(buffer.arrays()["reward"], [0.0, 10.0])


def test_add_batch_matches_sequential_adds_across_the_wrap():
    one_by_one, batched = ReplayBuffer(6), ReplayBuffer(6)
    _fill(one_by_one, range(10))
    batched.add_batch(*_batch(range(4)))
    batched.add_batch(*_batch(range(4, 10)))   # this write wraps around the ring
    for key, value in one_by_one.state_dict().items():
        np.testing.assert_array_equal(batched.state_dict()[key], value, err_msg=key)


def test_add_batch_larger_than_capacity_keeps_the_newest():
    buffer = ReplayBuffer(4)
    _fill(buffer, range(2))
    buffer.add_batch(*_batch(range(2, 12)))
    np.testing.assert_array_equal(buffer.arrays()["reward"], 10.0 * np.arange(8, 12))
    buffer.add(**_transition(12))
    np.testing.assert_array_equal(buffer.arrays()["reward"], 10.0 * np.arange(9, 13))


def test_add_batch_accepts_torch_column_vectors_and_scalar_ids():
    buffer = ReplayBuffer(10)
    states = torch.randn(3, 4, requires_grad=True)
    buffer.add_batch(states, torch.zeros(3, 1), torch.ones(3, 1), states * 2,
                     torch.tensor([False, True, False]), 7)
    arrays = buffer.arrays()
    np.testing.assert_allclose(arrays["state"], states.detach().numpy(), rtol=1e-6)
    np.testing.assert_array_equal(arrays["episode_id"], [7, 7, 7])
    np.testing.assert_array_equal(arrays["terminated"], [False, True, False])


def test_sample_shapes_dtypes_and_not_done():
    buffer = ReplayBuffer(50)
    _fill(buffer, range(30))
    batch = buffer.sample(64, np.random.default_rng(0))
    shapes = {"state": (64, 4), "action": (64, 1), "reward": (64, 1), "next_state": (64, 4),
              "not_done": (64, 1)}
    assert {key: tuple(value.shape) for key, value in batch.items()} == shapes
    assert all(value.dtype == torch.float32 for value in batch.values())
    # rows stay aligned: reward = 10 i, state = i, terminated iff i % 3 == 0
    index = batch["state"][:, 0].round().long()
    torch.testing.assert_close(batch["reward"][:, 0], 10.0 * index.float())
    torch.testing.assert_close(batch["not_done"][:, 0], (index % 3 != 0).float())
    assert 0 <= int(index.min()) and int(index.max()) < 30


def test_sample_reaches_every_stored_row_and_only_those():
    buffer = ReplayBuffer(10)
    _fill(buffer, range(3))
    index = buffer.sample(300, np.random.default_rng(1))["state"][:, 0].round().long()
    assert set(index.tolist()) == {0, 1, 2}
    _fill(buffer, range(3, 13))                          # wrapped: rows 3..12 stored
    index = buffer.sample(500, np.random.default_rng(2))["state"][:, 0].round().long()
    assert set(index.tolist()) == set(range(3, 13))


def test_state_and_next_state_row_counts_must_match():
    states, actions, rewards, next_states, done, ids = _batch(range(4))
    buffer = ReplayBuffer(10)
    with pytest.raises(InvalidInput, match="next_state has 3 rows, state has 4"):
        buffer.add_batch(states, actions, rewards, next_states[:3], done, ids)
    assert len(buffer) == 0


def test_sample_is_determined_by_the_rng():
    buffer = ReplayBuffer(100)
    _fill(buffer, range(100))
    first = buffer.sample(32, np.random.default_rng(42))
    again = buffer.sample(32, np.random.default_rng(42))
    other = buffer.sample(32, np.random.default_rng(43))
    for key in first:
        torch.testing.assert_close(first[key], again[key])
    assert not torch.equal(first["state"], other["state"])


@pytest.mark.parametrize("field", ["state", "action", "reward", "next_state"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_transition_is_refused_naming_the_field(field, bad):
    buffer = ReplayBuffer(10)
    _fill(buffer, range(2))
    row = _transition(5)
    if np.ndim(row[field]):
        row[field][1] = bad
    else:
        row[field] = bad
    with pytest.raises(InvalidInput, match=rf"^{field} contains non-finite"):
        buffer.add(**row)
    assert len(buffer) == 2


def test_one_bad_row_writes_nothing_from_the_batch():
    buffer = ReplayBuffer(10)
    states, actions, rewards, next_states, done, ids = _batch(range(5))
    next_states[3, 1] = np.nan
    with pytest.raises(InvalidInput, match="next_state"):
        buffer.add_batch(states, actions, rewards, next_states, done, ids)
    assert len(buffer) == 0


@pytest.mark.parametrize("change, message", [
    ({"state": np.zeros(3)}, "state has shape"),
    ({"action": 1.5}, "action outside"),
    ({"terminated": 1}, "terminated has dtype"),
    ({"episode_id": 1.0}, "episode_id has dtype"),
])
def test_malformed_transition_is_refused(change, message):
    buffer = ReplayBuffer(10)
    with pytest.raises(InvalidInput, match=message):
        buffer.add(**{**_transition(1), **change})
    assert len(buffer) == 0


def test_bad_construction_and_sampling_are_refused():
    with pytest.raises(InvalidInput, match="capacity"):
        ReplayBuffer(0)
    buffer = ReplayBuffer(5)
    with pytest.raises(InvalidInput, match="empty"):
        buffer.sample(4, np.random.default_rng(0))
    _fill(buffer, range(2))
    with pytest.raises(InvalidInput, match="batch_size"):
        buffer.sample(0, np.random.default_rng(0))


def test_state_dict_round_trip_resumes_exactly():
    original = ReplayBuffer(8)
    _fill(original, range(13))                 # wrapped: storage order != insertion order
    state = original.state_dict()
    assert all(isinstance(state[k], np.ndarray) for k in ("state", "reward", "terminated"))
    restored = ReplayBuffer(8)
    restored.load_state_dict(state)
    assert len(restored) == len(original)
    for key, value in original.arrays().items():
        np.testing.assert_array_equal(restored.arrays()[key], value, err_msg=key)
    for key, value in original.sample(16, np.random.default_rng(3)).items():
        torch.testing.assert_close(restored.sample(16, np.random.default_rng(3))[key], value)
    _fill(original, range(13, 16))
    _fill(restored, range(13, 16))
    np.testing.assert_array_equal(restored.arrays()["reward"], original.arrays()["reward"])


def test_state_dict_of_a_partly_filled_buffer_round_trips():
    original = ReplayBuffer(8)
    _fill(original, range(3))
    restored = ReplayBuffer(8)
    restored.load_state_dict(original.state_dict())
    _fill(original, range(3, 5))
    _fill(restored, range(3, 5))
    np.testing.assert_array_equal(restored.arrays()["reward"], original.arrays()["reward"])


def test_load_state_dict_refuses_a_mismatch_and_leaves_the_buffer_unchanged():
    source = ReplayBuffer(8)
    _fill(source, range(3))
    target = ReplayBuffer(4)
    _fill(target, range(2))
    with pytest.raises(InvalidInput, match="capacity 8"):
        target.load_state_dict(source.state_dict())
    one_row = ReplayBuffer(4)
    _fill(one_row, range(1))
    corrupt = one_row.state_dict() | {"next": 3}        # rows fit size 1, next does not
    with pytest.raises(InvalidInput, match="inconsistent size 1 / next 3"):
        target.load_state_dict(corrupt)
    with pytest.raises(InvalidInput, match="holds 1 rows, size says 2"):
        target.load_state_dict(one_row.state_dict() | {"size": 2, "next": 2})
    poisoned = ReplayBuffer(4)
    _fill(poisoned, range(2))
    poisoned_state = poisoned.state_dict()
    poisoned_state["reward"] = np.array([0.0, np.nan])
    with pytest.raises(InvalidInput, match="reward"):
        target.load_state_dict(poisoned_state)
    np.testing.assert_array_equal(target.arrays()["reward"], [0.0, 10.0])


def test_a_finite_value_beyond_float32_is_refused_naming_the_field_and_entry():
    """1e39 is finite in float64 storage and inf in the float32 the networks train in: one
    such row made every later model fit fail for as long as it stayed in the buffer."""
    buffer = ReplayBuffer(10)
    states, actions, rewards, next_states, done, ids = _batch(range(5))
    next_states[2, 3] = 1e39
    with pytest.raises(InvalidInput, match=r"next_state\[2, 3\] = 1e\+39: beyond float32"):
        buffer.add_batch(states, actions, rewards, next_states, done, ids)
    assert len(buffer) == 0
    rewards[4] = -3.5e38
    next_states[2, 3] = 3.0e38                         # within float32: stored
    with pytest.raises(InvalidInput, match=r"reward\[4\] = -3.5e\+38"):
        buffer.add_batch(states, actions, rewards, next_states, done, ids)
    rewards[4] = 0.0
    buffer.add_batch(states, actions, rewards, next_states, done, ids)
    assert bool(torch.isfinite(buffer.sample(64, np.random.default_rng(0))["next_state"]).all())
