"""Checkpoints of a training loop: one file, written atomically, holding everything a resume needs.

TorchRL's ``Trainer`` saves its own state with ``save_trainer_file`` but not the global RNGs, the
replay generators or the collector's env; a run resumed from it diverges. Here the loop hands every
stateful part (``state_dict``/``load_state_dict``) to :class:`Checkpointer`, which adds the torch,
numpy and Python RNG states, so a resumed run is bit-identical to an uninterrupted one on CPU.
The file's SHA-256 is kept in ``checkpoint.pt.sha256`` and checked before a resume; a checkpoint
written before digests existed (no such file) resumes unverified.
"""
from __future__ import annotations

import random
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_qvirl.record.atomic import atomic_torch_save
from torchrl_qvirl.record.digests import verify_file

__all__ = ["config_checkpointer", "Checkpointer", "get_rng_state", "set_rng_state", "tag_differences",
           "CHECKPOINT_FILE"]

CHECKPOINT_FILE = "checkpoint.pt"
CHECKPOINT_FORMAT = "torchrl_qvirl.loop/1"
#: A config value longer than this is cut in the message naming the entries that differ.
_MAX_VALUE_CHARS = 120


def get_rng_state() -> dict:
    """The global torch, numpy and Python RNG states."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _without_nulls(tag: Any) -> Any:
    """``tag`` with the None-valued entries of its (nested) dicts dropped."""
    if isinstance(tag, dict):
        return {k: _without_nulls(v) for k, v in tag.items() if v is not None}
    if isinstance(tag, (list, tuple)):
        return type(tag)(_without_nulls(v) for v in tag)
    return tag


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _MAX_VALUE_CHARS else text[:_MAX_VALUE_CHARS - 3] + "..."


def tag_differences(saved: Any, current: Any, where: str = "") -> list[str]:
    """The dotted entries where two (nested) tags differ, each as
    ``"key: <saved> in the checkpoint, <current> now"``."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current), key=str):
            name = f"{where}.{key}" if where else str(key)
            if key not in saved:
                out.append(f"{name}: absent in the checkpoint, {_short(current[key])} now")
            elif key not in current:
                out.append(f"{name}: {_short(saved[key])} in the checkpoint, absent now")
            else:
                out += tag_differences(saved[key], current[key], name)
        return out
    return [] if saved == current else [f"{where or 'tag'}: {_short(saved)} in the checkpoint, {_short(current)} now"]


class Checkpointer:
    """``directory/checkpoint.pt``, saved every ``every`` iterations (and on SIGINT/SIGTERM by the
    loop). ``tag`` (e.g. the recipe's config) is stored and must match on resume, so a checkpoint
    of another run is refused rather than silently continued. Entries whose value is None are left
    out of the comparison: a config option added later with a ``null`` (off) default leaves the
    checkpoints of the runs before it resumable."""

    def __init__(self, directory: str | Path, every: int, tag: Any = None):
        if int(every) < 1:
            raise ValueError(f"checkpoint every must be >= 1, got {every}")
        self.directory, self.every, self.tag = Path(directory), int(every), tag
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(f"checkpoint dir {self.directory} is a file")

    @property
    def path(self) -> Path:
        return self.directory / CHECKPOINT_FILE

    def save(self, iteration: int, stateful: dict, extra: dict) -> Path:
        state = {
            "format": CHECKPOINT_FORMAT, "iteration": int(iteration), "tag": self.tag, "rng": get_rng_state(),
            "stateful": {name: obj.state_dict() for name, obj in stateful.items()}, "extra": extra,
        }
        return atomic_torch_save(state, self.path, digest=True)

    def load(self, stateful: dict) -> dict | None:
        """Restore ``stateful`` from the checkpoint and return ``{"iteration", "extra", "rng"}``
        (the caller restores the RNGs last, see :func:`set_rng_state`), or None without a checkpoint.

        Raises:
            DigestError: the file differs from its ``checkpoint.pt.sha256`` (damaged since it was written).
            RuntimeError: the file is unreadable, or belongs to another run (the message names the config
                entries that differ, with both values)."""
        if not self.path.exists():
            return None
        try:
            state = torch.load(self.path, weights_only=False)
        except Exception as err:  # noqa: BLE001 -- any unreadable file: say which
            raise RuntimeError(f"{self.path}: unreadable checkpoint ({type(err).__name__}: {err})") from err
        verify_file(self.path)  # after the load, so a torn file is named as unreadable
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise RuntimeError(f"{self.path}: not a torchrl_qvirl training checkpoint")
        differences = tag_differences(_without_nulls(state["tag"]), _without_nulls(self.tag))
        if differences:
            raise RuntimeError(f"{self.path} belongs to another run ({'; '.join(differences)}); "
                               "use a new checkpoint dir or the same command")
        missing = set(stateful) - set(state["stateful"])
        if missing:
            raise RuntimeError(f"{self.path}: no state for {sorted(missing)}")
        for name, obj in stateful.items():
            obj.load_state_dict(state["stateful"][name])
        print(f"resumed from step {state['iteration']} ({self.path})", file=sys.stderr, flush=True)
        return {"iteration": state["iteration"], "extra": state["extra"], "rng": state["rng"]}


def config_checkpointer(cfg, part: str, *, keys=None, exclude=(), drop=()) -> Checkpointer | None:
    """The recipes' ``checkpoint.dir=DIR``: ``Checkpointer(DIR/<part>, every=checkpoint.every)`` when
    ``cfg.checkpoint.dir`` is set (else None), tagged with the resolved config entries ``keys`` (or all
    but ``exclude``), less the dotted entries ``drop`` (e.g. ``"actor.num_candidates"``: options
    used only after training), so only the same command resumes."""
    from omegaconf import OmegaConf

    if not (cfg.get("checkpoint") or {}).get("dir"):
        return None
    full = OmegaConf.to_container(cfg, resolve=True)
    tag = {k: full[k] for k in keys} if keys is not None else {k: v for k, v in full.items() if k not in exclude}
    for path in drop:
        *parents, leaf = path.split(".")
        node = tag
        for name in parents:
            node = node.get(name) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return Checkpointer(Path(cfg.checkpoint.dir) / part, every=cfg.checkpoint.every, tag=tag)
