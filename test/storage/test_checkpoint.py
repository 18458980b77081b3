"""Checkpoints: faithful round trip, corruption and foreign files refused, no code execution
on load, atomic writes, and 'latest' skipping a bad newest file."""
from __future__ import annotations

import logging
import os
import pickle
from collections import OrderedDict

import numpy as np
import pytest
import torch

from rthcp_core.storage import checkpoint as ckpt
from rthcp_core.storage.checkpoint import (CheckpointError, checkpoint_path, latest_checkpoint,
                                           list_checkpoints, load_checkpoint,
                                           load_latest_checkpoint, save_checkpoint)
from rthcp_core.validation import InvalidInput


def _payload() -> dict:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))
    rng = np.random.default_rng(0)
    return {
        "model": model.state_dict(),
        "actor": {"w": torch.randn(3, 5), "half": torch.randn(4).to(torch.bfloat16),
                  "mask": torch.tensor([True, False]), "scalar": torch.tensor(2.5)},
        "replay": {"states": rng.normal(size=(7, 4)).astype(np.float32),
                   "actions": rng.uniform(-1, 1, size=7),
                   "done": np.array([False, True, False]),
                   "counts": np.arange(5, dtype=np.uint16),
                   "strided": np.arange(12.0).reshape(3, 4).T,  # not contiguous
                   "big_endian": np.arange(3, dtype=">i4"),
                   "zero_d": np.array(3.0), "empty": np.zeros((0, 3)),
                   "empty_1d": np.zeros(0, dtype=np.int64)},   # an empty buffer's column
        "config": {"td3": {"tau": 0.005, "hidden": [400, 300], "name": "td3", "nan": None},
                   "planner": {"horizon": 5, "warm_start": True, "shape": (2, 3)},
                   1: "int keys survive", "huge": 10 ** 30},
        "meta": {"step": 60_000, "version": "0.1.0", "seed": np.int64(7),
                 "best": np.float32(301.5)},
    }


def _assert_same(actual, expected, where="payload"):
    if isinstance(expected, torch.Tensor):
        assert isinstance(actual, torch.Tensor), where
        assert actual.dtype == expected.dtype and actual.shape == expected.shape, where
        assert torch.equal(actual, expected.detach()), where
    elif isinstance(expected, np.ndarray):
        assert isinstance(actual, np.ndarray), where
        assert actual.dtype == expected.dtype.newbyteorder("="), where
        np.testing.assert_array_equal(actual, expected, err_msg=where)
    elif isinstance(expected, np.generic):
        assert type(actual) is type(expected) and actual == expected, where
    elif isinstance(expected, dict):
        assert list(actual) == list(expected), where
        for key in expected:
            _assert_same(actual[key], expected[key], f"{where}[{key!r}]")
    elif isinstance(expected, (list, tuple)):
        assert type(actual) is type(expected) and len(actual) == len(expected), where
        for i, (a, e) in enumerate(zip(actual, expected)):
            _assert_same(a, e, f"{where}[{i}]")
    else:
        assert type(actual) is type(expected) and actual == expected, where


def test_round_trip_keeps_tensors_arrays_scalars_and_config(tmp_path):
    payload = _payload()
    path = save_checkpoint(tmp_path / "run" / "checkpoint_00000001.pt", payload)
    loaded = load_checkpoint(path)
    _assert_same(loaded, payload)
    model = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))
    model.load_state_dict(loaded["model"])  # a state_dict comes back usable


def test_parameters_with_grad_are_stored_detached(tmp_path):
    weight = torch.nn.Parameter(torch.ones(3))
    (weight * 2).sum().backward()
    loaded = load_checkpoint(save_checkpoint(tmp_path / "p.pt", {"w": weight}))
    assert type(loaded["w"]) is torch.Tensor and not loaded["w"].requires_grad
    assert torch.equal(loaded["w"], torch.ones(3))


@pytest.mark.parametrize("bad, where", [
    ({"x": {1, 2}}, r"payload\['x'\].*set"),
    ({"x": [0, object()]}, r"payload\['x'\]\[1\].*object"),
    ({"x": {(1, 2): 3}}, r"payload\['x'\].*keys"),
    ({"__rthcp__": 1}, "reserved"),
    ({"x": np.array(["a", "b"])}, "dtype"),
    ({"x": torch.ones(2).to_sparse()}, "dense"),
    ([1, 2], "must be a dict"),
])
def test_unstorable_values_are_refused_naming_where(tmp_path, bad, where):
    with pytest.raises(InvalidInput, match=where):
        save_checkpoint(tmp_path / "bad.pt", bad)
    assert list(tmp_path.iterdir()) == []  # refused before touching the disk


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "nope.pt")


@pytest.mark.parametrize("keep_fraction", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated_file_is_refused_naming_it(tmp_path, keep_fraction):
    path = save_checkpoint(tmp_path / "c.pt", _payload())
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    with pytest.raises(CheckpointError, match="c.pt: not a readable checkpoint"):
        load_checkpoint(path)


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def test_flipped_byte_in_tensor_data_is_refused(tmp_path):
    marker = torch.arange(64, dtype=torch.float64) * 1.2345
    path = save_checkpoint(tmp_path / "c.pt", {"w": marker, "config": {"a": 1}})
    offset = path.read_bytes().find(marker.numpy().tobytes())
    assert offset > 0
    _flip(path, offset + 37)
    with pytest.raises(CheckpointError, match="c.pt"):
        load_checkpoint(path)


def test_flipped_byte_in_config_string_is_refused_by_the_checksum(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"config": {"name": "pendulum_swing_up"}})
    offset = path.read_bytes().find(b"pendulum_swing_up")
    assert offset > 0
    _flip(path, offset + 3)  # 'd' -> 't': still a valid pickle, different content
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_no_single_byte_flip_loads_a_different_payload(tmp_path):
    """Sweep every byte of a small checkpoint: each flip is refused or harmless (padding)."""
    payload = {"w": torch.arange(6, dtype=torch.float32), "a": np.arange(3),
               "config": {"k": 0.5, "name": "x"}}
    original = save_checkpoint(tmp_path / "orig.pt", payload).read_bytes()
    path = tmp_path / "c.pt"
    refused = 0
    for offset in range(len(original)):
        data = bytearray(original)
        data[offset] ^= 0x01
        path.write_bytes(bytes(data))
        try:
            loaded = load_checkpoint(path)
        except CheckpointError:
            refused += 1
            continue
        _assert_same(loaded, payload, f"flip at {offset}")
    assert refused > len(original) // 4  # the sweep really did hit data, not just padding


@pytest.mark.parametrize("content", [b"", b"hello, not a checkpoint\n", b"PK\x03\x04junk"])
def test_non_checkpoint_bytes_are_refused(tmp_path, content):
    path = tmp_path / "x.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match="x.pt"):
        load_checkpoint(path)


def test_plain_torch_file_is_not_taken_for_a_checkpoint(tmp_path):
    path = tmp_path / "model.pt"
    torch.save({"weight": torch.ones(2)}, path)
    with pytest.raises(CheckpointError, match="not an rthcp-checkpoint file"):
        load_checkpoint(path)


def test_other_format_version_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt, "FORMAT_VERSION", 99)
    path = save_checkpoint(tmp_path / "future.pt", {"a": 1})
    monkeypatch.undo()
    with pytest.raises(CheckpointError, match="future.pt: format version 99, this code reads"):
        load_checkpoint(path)


class _Malicious:
    """Unpickling this creates a directory: the side effect we must never see."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("container", ["raw_pickle", "torch_zip", "inside_envelope"])
def test_malicious_pickle_is_not_executed(tmp_path, container):
    marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint_00000009.pt"
    if container == "raw_pickle":
        path.write_bytes(pickle.dumps({"model": _Malicious(marker)}))
    elif container == "torch_zip":
        torch.save({"model": _Malicious(marker)}, path)
    else:
        torch.save({"format": ckpt.FORMAT_NAME, "version": ckpt.FORMAT_VERSION,
                    "sha256": "0" * 64, "payload": {"x": _Malicious(marker)}}, path)
    pickle.loads(pickle.dumps(_Malicious(tmp_path / "control")))  # the payload does work...
    assert (tmp_path / "control").is_dir()
    with pytest.raises(CheckpointError, match="checkpoint_00000009.pt: not a readable"):
        load_checkpoint(path)
    assert not marker.exists()  # ...but loading never ran it
    assert latest_checkpoint(tmp_path) is None
    assert not marker.exists()


def test_atomic_write_leaves_no_temp_files_and_replaces(tmp_path):
    path = tmp_path / "checkpoint_00000001.pt"
    save_checkpoint(path, {"v": 1})
    save_checkpoint(path, {"v": 2})
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    assert load_checkpoint(path) == {"v": 2}


def test_failed_write_keeps_the_old_file_and_cleans_up(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint_00000001.pt"
    save_checkpoint(path, {"v": 1})

    def dies_half_way(obj, file):
        file.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt  # Ctrl-C in the middle of torch.save

    monkeypatch.setattr(ckpt.torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"v": 2})
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    assert load_checkpoint(path) == {"v": 1}


def test_naming_and_listing(tmp_path):
    assert checkpoint_path(tmp_path, 60_000).name == "checkpoint_00060000.pt"
    assert checkpoint_path(tmp_path, 123_456_789).name == "checkpoint_123456789.pt"
    for bad in (-1, 1.0, True):
        with pytest.raises(InvalidInput, match="step"):
            checkpoint_path(tmp_path, bad)
    for step in (5000, 200, 123_456_789, 99_999_999):   # by step, not name, past 8 digits
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    (tmp_path / "checkpoint_latest.pt").write_bytes(b"x")  # not a step name: ignored
    (tmp_path / ".checkpoint_00999999.pt.abc.tmp").write_bytes(b"x")  # leftover temp: ignored
    assert [s for s, _ in list_checkpoints(tmp_path)] == [200, 5000, 99_999_999, 123_456_789]
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 123_456_789)


def test_latest_skips_a_corrupt_newest_file_with_a_warning(tmp_path, caplog):
    for step in (1000, 2000):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step})
    newest = checkpoint_path(tmp_path, 3000)
    save_checkpoint(newest, {"step": 3000})
    newest.write_bytes(newest.read_bytes()[:-100])  # killed mid-copy
    with caplog.at_level(logging.WARNING, logger="rthcp_core.storage.checkpoint"):
        found = load_latest_checkpoint(tmp_path)
    assert found is not None
    path, payload = found
    assert path == checkpoint_path(tmp_path, 2000) and payload == {"step": 2000}
    assert any("checkpoint_00003000.pt" in record.getMessage() for record in caplog.records)


def test_latest_of_empty_or_missing_directory_is_none(tmp_path):
    assert latest_checkpoint(tmp_path) is None
    assert latest_checkpoint(tmp_path / "not_yet_created") is None
    (tmp_path / "file").write_bytes(b"")
    with pytest.raises(CheckpointError, match="not a directory"):
        latest_checkpoint(tmp_path / "file")


def test_bytes_written_are_independent_of_views(tmp_path):
    """A view of a big tensor is saved as itself, not with its whole storage."""
    big = torch.zeros(1_000_000)
    path = save_checkpoint(tmp_path / "v.pt", {"row": big[:10]})
    assert path.stat().st_size < 10_000
    assert torch.equal(load_checkpoint(path)["row"], torch.zeros(10))


def test_ordered_dict_state_dict_loads_into_a_module(tmp_path):
    state = OrderedDict(weight=torch.ones(2, 3), bias=torch.zeros(2))
    loaded = load_checkpoint(save_checkpoint(tmp_path / "s.pt", {"m": state}))
    layer = torch.nn.Linear(3, 2)
    layer.load_state_dict(loaded["m"])
    assert torch.equal(layer.weight.detach(), torch.ones(2, 3))


def _retampered(path, change) -> None:
    """Rewrite the file with ``change`` applied to its stored payload, checksum kept."""
    envelope = torch.load(path, weights_only=True)
    change(envelope["payload"])
    torch.save(envelope, path)


@pytest.mark.parametrize("change", [
    lambda p: p.__setitem__("w", p["w"].reshape(3, 2)),                  # same bytes, shape
    lambda p: p.__setitem__("w", p["w"].view(torch.int32)),              # same bytes, dtype
    lambda p: p.__setitem__("seq", tuple(p["seq"])),                     # list -> tuple
    lambda p: p.__setitem__("flag", 1),                                  # True -> 1
], ids=["shape", "dtype", "list-tuple", "bool-int"])
def test_a_change_that_keeps_the_bytes_is_still_a_checksum_mismatch(tmp_path, change):
    path = save_checkpoint(tmp_path / "c.pt", {"w": torch.arange(6, dtype=torch.float32),
                                               "seq": [1, 2], "flag": True})
    _retampered(path, change)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)


def test_a_malformed_numpy_marker_is_refused_even_with_a_valid_checksum(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"a": np.arange(3)})
    envelope = torch.load(path, weights_only=True)
    envelope["payload"]["a"]["data"] = "not a tensor"
    envelope["sha256"] = ckpt._digest(envelope["payload"])
    torch.save(envelope, path)
    with pytest.raises(CheckpointError, match=r"malformed numpy marker at payload\['a'\]"):
        load_checkpoint(path)


def test_saved_files_are_world_readable(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"x": 1})
    assert path.stat().st_mode & 0o777 == 0o644       # not mkstemp's 0600


def test_require_finite_tensors_names_the_non_finite_tensor_and_ignores_the_rest():
    """A checksum proves a file is what was saved, not that the weights are usable: a
    diverged learner saves NaN weights with a valid checksum."""
    from rthcp_core.storage.checkpoint import require_finite_tensors
    tree = {"actor": OrderedDict(w=torch.ones(3), b=torch.tensor([0.0, float("nan")])),
            "generator": torch.zeros(4, dtype=torch.uint8), "loss": float("nan"),
            "replay": [np.array([1.0, np.inf])]}
    with pytest.raises(InvalidInput, match=r"agent\['actor'\]\['b'\] has 1 non-finite value\(s\) "
                                           r"of 2 \(entry 1 = nan\)"):
        require_finite_tensors("agent", tree)
    tree["actor"]["b"] = torch.zeros(2)
    with pytest.raises(InvalidInput, match=r"agent\['replay'\]\[0\] has 1 non-finite"):
        require_finite_tensors("agent", tree)
    tree["replay"] = []
    require_finite_tensors("agent", tree)     # ints and plain floats are not weights
