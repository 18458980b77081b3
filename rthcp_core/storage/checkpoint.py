"""Checkpoints that are written atomically and loaded without running anyone's code.

A training run on a robot is killed at arbitrary moments (Ctrl-C, power, OOM), and a
checkpoint may come from someone else's machine. So:

* a save goes to a temp file in the target directory, is fsynced and then ``os.replace``d
  over the target: a reader sees the old file or the new one, never half of one;
* a load uses ``torch.load(weights_only=True)``, which only rebuilds tensors and plain
  containers and refuses any other pickled global (no ``__reduce__`` payload runs);
* the file carries a format name, a format version and a sha256 over a canonical walk of the
  whole content (keys, scalars, dtypes, shapes, tensor bytes), so a truncated, bit-flipped
  or foreign file is refused with a ``CheckpointError`` instead of loading wrong weights.

Storable values: dicts (str or int keys), lists, tuples, str, int, float, bool, None, torch
tensors (saved detached, on CPU), numpy arrays and numpy scalars (stored as tensors with a
marker and returned as numpy again). Anything else is refused at save time.

Naming: ``checkpoint_<step:08d>.pt``; "latest" is the highest step that loads cleanly, found
by scanning the directory (no symlink to update, so nothing to get out of step).
"""
from __future__ import annotations

import hashlib
import logging
import os
import re
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rthcp_core.validation import CheckpointError, InvalidInput

logger = logging.getLogger(__name__)

FORMAT_NAME = "rthcp-checkpoint"
FORMAT_VERSION = 1
_MARK = "__rthcp__"  # key of the marker dicts that stand for numpy values
_NAME_PATTERN = re.compile(r"checkpoint_(\d{8,})\.pt")


# -- encoding: payload <-> tree of plain containers and tensors -------------------------

def _encode(value: Any, where: str) -> Any:
    if isinstance(value, torch.Tensor):
        if value.layout != torch.strided or value.is_quantized:
            raise InvalidInput(f"{where}: only dense tensors can be stored, got {value.layout}")
        return value.detach().to("cpu").contiguous().clone()
    if isinstance(value, np.ndarray):
        return {_MARK: "ndarray", "data": _numpy_to_tensor(value, where)}
    if isinstance(value, np.generic) and not isinstance(value, (np.str_, np.bytes_)):
        return {_MARK: "npscalar", "data": _numpy_to_tensor(np.asarray(value), where)}
    if value is None or type(value) in (bool, int, float, str):
        return value
    if isinstance(value, np.str_):
        return str(value)
    if type(value) in (list, tuple):
        items = [_encode(item, f"{where}[{i}]") for i, item in enumerate(value)]
        return items if type(value) is list else tuple(items)
    if isinstance(value, dict):  # dict, OrderedDict (a state_dict) and friends
        encoded = {}
        for key, item in value.items():
            if type(key) not in (str, int):
                raise InvalidInput(f"{where}: dict keys must be str or int, got "
                                   f"{type(key).__name__} {key!r}")
            if key == _MARK:
                raise InvalidInput(f"{where}: the key {_MARK!r} is reserved")
            encoded[key] = _encode(item, f"{where}[{key!r}]")
        return encoded
    raise InvalidInput(f"{where}: cannot store a {type(value).__qualname__} ({value!r:.80}); "
                       "convert it to a tensor, array or plain Python value first")


def _numpy_to_tensor(array: np.ndarray, where: str) -> torch.Tensor:
    if array.dtype.kind not in "biufc":
        raise InvalidInput(f"{where}: numpy dtype {array.dtype} cannot be stored")
    # a fresh C-ordered, native-endian copy (ascontiguousarray would turn 0-d into 1-d)
    native = np.array(array, dtype=array.dtype.newbyteorder("="), order="C", copy=True)
    try:
        return torch.from_numpy(native)
    except TypeError as error:
        raise InvalidInput(f"{where}: numpy dtype {array.dtype} cannot be stored: {error}") \
            from None


def _decode(value: Any, where: str) -> Any:
    if isinstance(value, dict):
        if _MARK in value:
            kind, data = value.get(_MARK), value.get("data")
            if set(value) != {_MARK, "data"} or kind not in ("ndarray", "npscalar") \
                    or not isinstance(data, torch.Tensor):
                raise CheckpointError(f"malformed numpy marker at {where}")
            array = data.numpy()
            return array[()] if kind == "npscalar" else array
        return {key: _decode(item, f"{where}[{key!r}]") for key, item in value.items()}
    if isinstance(value, list):
        return [_decode(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if isinstance(value, tuple):
        return tuple(_decode(item, f"{where}[{i}]") for i, item in enumerate(value))
    return value


def _digest(tree: Any) -> str:
    """sha256 of an unambiguous, order-preserving serialisation of an encoded tree."""
    hasher = hashlib.sha256()
    update = hasher.update

    def blob(tag: bytes, data: bytes) -> None:
        update(tag + struct.pack("<Q", len(data)))
        update(data)

    def walk(value: Any) -> None:
        if value is None:
            update(b"N")
        elif value is True or value is False:
            update(b"B1" if value else b"B0")
        elif type(value) is int:
            blob(b"I", str(value).encode())
        elif type(value) is float:
            update(b"F" + struct.pack("<d", value))
        elif type(value) is str:
            blob(b"S", value.encode("utf-8", "surrogatepass"))
        elif isinstance(value, torch.Tensor):
            blob(b"T", f"{value.dtype}{tuple(value.shape)}".encode())
            if value.numel() == 0:      # an empty buffer; torch cannot view it as bytes
                update(struct.pack("<Q", 0))
            else:
                raw = value.detach().contiguous().reshape(-1).view(torch.uint8).numpy()
                update(struct.pack("<Q", raw.nbytes))
                update(raw)
        elif type(value) in (list, tuple):
            update((b"L" if type(value) is list else b"U") + struct.pack("<Q", len(value)))
            for item in value:
                walk(item)
        elif type(value) is dict:
            update(b"D" + struct.pack("<Q", len(value)))
            for key, item in value.items():
                walk(key)
                walk(item)
        else:  # only reachable from a file torch let through with an unexpected type
            raise CheckpointError(f"unexpected stored type {type(value).__qualname__}")

    walk(tree)
    return hasher.hexdigest()


# -- files -------------------------------------------------------------------------------

def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """Write ``payload`` to ``path`` atomically; returns the path.

    Unstorable values raise InvalidInput naming where they are, before any file is touched.
    """
    path = Path(path)
    if not isinstance(payload, dict):
        raise InvalidInput(f"payload must be a dict, got {type(payload).__qualname__}")
    encoded = _encode(payload, "payload")
    envelope = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                "sha256": _digest(encoded), "payload": encoded}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            torch.save(envelope, file)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temp_name, 0o644)  # mkstemp makes it 0600
        os.replace(temp_name, path)
    except BaseException:
        try:
            os.unlink(temp_name)
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(path.parent)
    return path


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable; not possible on every platform, hence best effort."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load and verify a checkpoint written by ``save_checkpoint``; tensors land on the CPU."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        envelope = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, foreign pickle, refused global, ...
        reason = str(error).splitlines()[0] if str(error) else ""
        raise CheckpointError(f"{path}: not a readable checkpoint "
                              f"({type(error).__name__}: {reason[:200]})") from error
    if not isinstance(envelope, dict) or envelope.get("format") != FORMAT_NAME:
        raise CheckpointError(f"{path}: not an {FORMAT_NAME} file")
    version = envelope.get("version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version!r}, this code reads "
                              f"version {FORMAT_VERSION}")
    if "payload" not in envelope or not isinstance(envelope.get("sha256"), str):
        raise CheckpointError(f"{path}: envelope lacks payload or checksum")
    try:
        actual = _digest(envelope["payload"])
    except CheckpointError as error:
        raise CheckpointError(f"{path}: {error}") from None
    if actual != envelope["sha256"]:
        raise CheckpointError(f"{path}: checksum mismatch, the file is corrupt "
                              f"(stored {envelope['sha256'][:12]}..., computed {actual[:12]}...)")
    try:
        payload = _decode(envelope["payload"], "payload")
    except CheckpointError as error:
        raise CheckpointError(f"{path}: {error}") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: payload is a {type(payload).__qualname__}, not a dict")
    return payload


def require_finite_tensors(where: str, tree: Any) -> None:
    """Refuse NaN / inf in any floating tensor (or array) of ``tree``, naming it.

    The checksum only proves the file is what was saved: a learner whose fit or update
    diverged saves NaN weights with a valid checksum, and a planner planning with them
    samples at random (every score is NaN). Raises InvalidInput naming the tensor's path
    (``where['actor']['0.weight']``), how many entries are bad and the first of them.
    """
    if isinstance(tree, dict):
        for key, item in tree.items():
            require_finite_tensors(f"{where}[{key!r}]", item)
        return
    if isinstance(tree, (list, tuple)):
        for i, item in enumerate(tree):
            require_finite_tensors(f"{where}[{i}]", item)
        return
    if isinstance(tree, np.ndarray) and tree.dtype.kind in "fc":
        tree = torch.from_numpy(np.ascontiguousarray(tree))
    if not isinstance(tree, torch.Tensor) or not (tree.is_floating_point()
                                                  or tree.is_complex()):
        return
    bad = ~torch.isfinite(tree.detach()).reshape(-1)
    if bool(bad.any()):
        first = int(bad.nonzero()[0])
        raise InvalidInput(f"{where} has {int(bad.sum())} non-finite value(s) of "
                           f"{tree.numel()} (entry {first} = "
                           f"{tree.detach().reshape(-1)[first].item()}): refused")


def checkpoint_path(directory: str | os.PathLike, step: int) -> Path:
    """Where the checkpoint of training step ``step`` lives: ``checkpoint_<step:08d>.pt``."""
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise InvalidInput(f"step must be a non-negative integer, got {step!r}")
    return Path(directory) / f"checkpoint_{int(step):08d}.pt"


def list_checkpoints(directory: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of every file named like a checkpoint, oldest first; nothing is loaded."""
    directory = Path(directory)
    if not directory.exists():
        return []
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a directory")
    found = []
    for entry in directory.iterdir():
        match = _NAME_PATTERN.fullmatch(entry.name)
        if match and entry.is_file():
            found.append((int(match.group(1)), entry))
    return sorted(found, key=lambda item: (item[0], item[1].name))


def load_latest_checkpoint(directory: str | os.PathLike) -> tuple[Path, dict] | None:
    """The newest checkpoint that loads cleanly, with its payload; corrupt ones are skipped
    with a warning (a run killed mid-write on a filesystem without atomic rename, or a bad
    disk, must not stop a resume). None when there is none."""
    for _, path in reversed(list_checkpoints(directory)):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as error:
            logger.warning("skipping unusable checkpoint: %s", error)
    return None


def latest_checkpoint(directory: str | os.PathLike) -> Path | None:
    """Path of the newest checkpoint that loads cleanly (see ``load_latest_checkpoint``)."""
    found = load_latest_checkpoint(directory)
    return None if found is None else found[0]
