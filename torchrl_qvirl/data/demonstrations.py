"""Demonstrations as TensorDicts of transitions in TorchRL's layout: save, load, validate, draw.

Layout (``N`` transitions, rows of one trajectory contiguous and in time order)::

    observation            [N, *obs]      action                 [N, *act]
    ("next", "observation") [N, *obs]      ("next", "reward")      [N, 1]
    ("next", "terminated") [N, 1] bool     ("next", "truncated")   [N, 1] bool
    ("next", "done")       [N, 1] bool     traj_id [N] int64       step [N] int64

Saved with tensordict's memmap (:meth:`TensorDict.memmap`), so a pool is read lazily, with a
``digests.json`` holding each file's SHA-256. Plain ``.npz`` files are accepted with the keys of :data:`NPZ_KEYS`.
"""
from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Bounded, Categorical, OneHot, TensorSpec

from torchrl_qvirl.record.atomic import atomic_directory
from torchrl_qvirl.record.digests import DigestError, verify_folder

__all__ = [
    "DemonstrationError",
    "concat_rollouts",
    "transitions_to_pool",
    "NPZ_KEYS",
    "REQUIRED_KEYS",
    "check_memmap_files",
    "load_demonstrations",
    "sample_trajectories",
    "save_demonstrations",
    "trajectory_ids",
    "validate_demonstrations",
]

REQUIRED_KEYS: tuple[NestedKey, ...] = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
    "traj_id",
    "step",
)

#: ``.npz`` key -> TensorDict key. ``done`` and ``step`` are optional in the file
#: (``done = terminated | truncated``; ``step`` counts from 0 within each ``traj_id``).
NPZ_KEYS: dict[str, NestedKey] = {
    "observation": "observation",
    "action": "action",
    "next_observation": ("next", "observation"),
    "reward": ("next", "reward"),
    "terminated": ("next", "terminated"),
    "truncated": ("next", "truncated"),
    "done": ("next", "done"),
    "traj_id": "traj_id",
    "step": "step",
}
_NPZ_OPTIONAL = ("done", "step")
_FLAG_KEYS = (("next", "terminated"), ("next", "truncated"), ("next", "done"))
#: The ``kind`` in a pool's digest manifest; a pool written before manifests is recognised by its meta.json.
POOL_KIND = "demonstrations"
_POOL_LEGACY_FILE = "meta.json"


class DemonstrationError(ValueError):
    """A demonstration set failed validation; the message names the key and the offending row.

    Examples:
        >>> from torchrl_qvirl.data import DemonstrationError, validate_demonstrations
        >>> from torchrl_qvirl.envs import TabularEnv, gridworld_d2
        >>> exp = gridworld_d2()
        >>> bad = exp.demonstrations.clone()
        >>> bad["action"][3] = 7                                        # the gridworld has 4 actions
        >>> try:
        ...     validate_demonstrations(bad, action_spec=TabularEnv(exp.mdp).action_spec)
        ... except DemonstrationError as err:
        ...     print(isinstance(err, ValueError), err)
        True 'action' at row 3 is 7, outside the 4 actions [0, 3]
    """


def _key_name(key: NestedKey) -> str:
    return key if isinstance(key, str) else ".".join(key)


def _first_index(mask: torch.Tensor) -> int:
    """First row (dim 0) where ``mask`` (any trailing dims) holds."""
    rows = mask.reshape(mask.shape[0], -1).any(-1)
    return int(rows.nonzero()[0, 0])


def _chains(observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
    """``[N - 1]`` bool: row ``i``'s next observation is row ``i + 1``'s observation (all trailing dims)."""
    n = observation.shape[0]
    return (next_observation[:-1] == observation[1:]).reshape(max(n - 1, 0), -1).all(-1)


def _check_chaining(td: TensorDictBase, observation_key: NestedKey, where: Path) -> None:
    """Inside a trajectory, each row's next observation must be the next row's observation: rows out of
    time order (or a corrupt pool) break the chain. Run after :func:`validate_demonstrations`."""
    traj = td.get("traj_id").reshape(-1)
    inside = (traj[1:] == traj[:-1]) & ~td.get(("next", "done")).reshape(-1)[:-1]
    bad = inside & ~_chains(td.get(observation_key), td.get(("next", observation_key)))
    if bad.any():
        i = _first_index(bad)
        name = _key_name(observation_key)
        raise DemonstrationError(f"{where}: row {i}'s 'next.{name}' is not row {i + 1}'s '{name}' inside traj_id "
                                 f"{int(traj[i])} (rows out of time order, or a corrupt pool; pass chained=False "
                                 "for a pool whose rows do not chain by design)")


def trajectory_ids(td: TensorDictBase) -> torch.Tensor:
    """Distinct ``traj_id`` values in order of first appearance.

    Examples:
        >>> from torchrl_qvirl.data import trajectory_ids
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations                       # 22 transitions of 5 runs
        >>> trajectory_ids(demos).tolist()
        [0, 1, 2, 3, 4]
        >>> trajectory_ids(demos[4:14]).tolist()                        # rows 4-13: runs 1 and 2
        [1, 2]
    """
    ids = td.get("traj_id")
    uniq, first = np.unique(ids.numpy(), return_index=True)
    return torch.as_tensor(uniq[np.argsort(first)])


def _steps_from_traj(traj_id: torch.Tensor) -> torch.Tensor:
    step = torch.zeros_like(traj_id)
    for i in range(1, traj_id.shape[0]):
        step[i] = step[i - 1] + 1 if traj_id[i] == traj_id[i - 1] else 0
    return step


def validate_demonstrations(
    td: TensorDictBase,
    *,
    observation_spec: TensorSpec | None = None,
    action_spec: TensorSpec | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> TensorDictBase:
    """Check a demonstration set; raise :class:`DemonstrationError` naming the key and row.

    Checks: non-empty; the keys of :data:`REQUIRED_KEYS`; one batch dim; finite floats; boolean
    flags with ``done = terminated | truncated``; each trajectory ends with ``done`` and has no
    ``done`` before its last row; observations (and next observations) of the
    spec's shape and dtype; actions of the spec's shape, dtype and range (number of actions for
    ``Categorical``/``OneHot``, bounds for ``Bounded``); trajectories contiguous (a ``traj_id``
    never reappears after another one started) with ``step`` increasing by one.

    Returns ``td`` unchanged, for chaining.

    Examples:
        >>> from torchrl_qvirl.data import DemonstrationError, validate_demonstrations
        >>> from torchrl_qvirl.envs import TabularEnv, gridworld_d2
        >>> exp = gridworld_d2()
        >>> env = TabularEnv(exp.mdp)
        >>> demos = validate_demonstrations(exp.demonstrations, observation_spec=env.observation_spec["observation"],
        ...                                 action_spec=env.action_spec)
        >>> demos is exp.demonstrations                                 # returned unchanged
        True
        >>> try:
        ...     validate_demonstrations(exp.demonstrations[:3])           # run 0 without its last row
        ... except DemonstrationError as err:
        ...     print("refused:", "done" in str(err))
        refused: True
    """
    if td.batch_dims != 1:
        raise DemonstrationError(f"demonstrations must have one batch dim [N], got batch_size={tuple(td.batch_size)}")
    if td.batch_size[0] == 0:
        raise DemonstrationError("demonstrations are empty (0 transitions)")
    required = [observation_key if k == "observation" else action_key if k == "action" else k for k in REQUIRED_KEYS]
    required = [("next", observation_key) if k == ("next", "observation") else k for k in required]
    keys = set(td.keys(True, True))
    missing = [_key_name(k) for k in required if k not in keys]
    if missing:
        raise DemonstrationError(f"demonstrations are missing the keys {missing}")
    for key, value in td.items(True, True):
        if value.is_floating_point():
            bad = ~torch.isfinite(value)
            if bad.any():
                raise DemonstrationError(f"'{_key_name(key)}' has a NaN/inf at row {_first_index(bad)}")
    for key in _FLAG_KEYS:
        flag = td.get(key)
        if flag.dtype != torch.bool:
            raise DemonstrationError(f"'{_key_name(key)}' must be bool, got {flag.dtype}")
        if flag.shape != (td.batch_size[0], 1):
            raise DemonstrationError(f"'{_key_name(key)}' must be [N, 1], got {tuple(flag.shape)}")
    done_mismatch = td.get(("next", "done")) != (td.get(("next", "terminated")) | td.get(("next", "truncated")))
    if done_mismatch.any():
        raise DemonstrationError(f"'next.done' != terminated | truncated at row {_first_index(done_mismatch)}")
    reward = td.get(("next", "reward"))
    if reward.shape != (td.batch_size[0], 1):
        raise DemonstrationError(f"'next.reward' must be [N, 1], got {tuple(reward.shape)}")
    if observation_spec is not None:
        for key in (observation_key, ("next", observation_key)):
            _check_against_spec(td.get(key), observation_spec, _key_name(key))
    if action_spec is not None:
        _check_against_spec(td.get(action_key), action_spec, _key_name(action_key))
    _check_trajectories(td)
    return td


def _check_against_spec(value: torch.Tensor, spec: TensorSpec, name: str) -> None:
    expected = tuple(spec.shape)
    if tuple(value.shape[1:]) != expected:
        raise DemonstrationError(f"'{name}' rows have shape {tuple(value.shape[1:])}, the spec expects {expected}")
    if value.dtype != spec.dtype:
        raise DemonstrationError(f"'{name}' has dtype {value.dtype}, the spec expects {spec.dtype}")
    if isinstance(spec, OneHot):
        bad = ((value != 0) & (value != 1)).any(-1) | (value.long().sum(-1) != 1)
        if bad.any():
            raise DemonstrationError(f"'{name}' is not one-hot at row {_first_index(bad)}")
    elif isinstance(spec, Categorical):
        n = spec.space.n
        bad = (value < 0) | (value >= n)
        if bad.any():
            i = _first_index(bad)
            raise DemonstrationError(
                f"'{name}' at row {i} is {value[i].tolist()}, outside the {n} actions [0, {n - 1}]"
            )
    elif isinstance(spec, Bounded):
        low, high = spec.space.low, spec.space.high
        bad = (value < low) | (value > high)
        if bad.any():
            i = _first_index(bad)
            raise DemonstrationError(f"'{name}' at row {i} is outside the spec bounds [{low.tolist()}, {high.tolist()}]")


def _check_trajectories(td: TensorDictBase) -> None:
    traj = td.get("traj_id").reshape(-1)
    step = td.get("step").reshape(-1)
    if traj.is_floating_point() or step.is_floating_point():
        raise DemonstrationError("'traj_id' and 'step' must be integer tensors")
    change = torch.ones_like(traj, dtype=torch.bool)
    change[1:] = traj[1:] != traj[:-1]
    starts = traj[change]
    if starts.unique().numel() != starts.numel():
        seen = set()
        for i in change.nonzero().reshape(-1).tolist():
            t = int(traj[i])
            if t in seen:
                raise DemonstrationError(f"'traj_id' {t} reappears at row {i}: its rows are not contiguous")
            seen.add(t)
    expected = torch.zeros_like(step)
    expected[1:] = torch.where(change[1:], step[1:], step[:-1] + 1)
    expected[0] = step[0]
    bad = step != expected
    if bad.any():
        i = _first_index(bad)
        raise DemonstrationError(
            f"'step' jumps from {int(step[i - 1])} to {int(step[i])} at row {i} inside traj_id {int(traj[i])} (a gap)"
        )
    done = td.get(("next", "done")).reshape(-1)
    last = torch.ones_like(change)
    last[:-1] = change[1:]
    open_end = last & ~done
    if open_end.any():
        i = _first_index(open_end)
        raise DemonstrationError(f"traj_id {int(traj[i])} ends at row {i} without 'next.done' (a cut trajectory: "
                                 "set truncated=True on its last transition)")
    early = done & ~last
    if early.any():
        i = _first_index(early)
        raise DemonstrationError(f"'next.done' at row {i} is not the last row of traj_id {int(traj[i])} "
                                 "(two episodes under one id?)")


def save_demonstrations(td: TensorDictBase, path: str | Path, *, overwrite: bool = False, **validate_kwargs) -> Path:
    """Validate and write ``td`` as a tensordict memmap directory at ``path``, atomically, with a
    ``digests.json`` of every file's SHA-256 (checked by :func:`load_demonstrations`).

    An existing pool at ``path`` is replaced; anything else there (a regular file, a folder of other
    files) raises ``FileExistsError`` unless ``overwrite=True``, so a mistyped path destroys nothing.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.data import load_demonstrations, save_demonstrations
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = save_demonstrations(demos, Path(folder.name) / "pool")
        >>> sorted(p.name for p in path.iterdir())                      # a tensordict memmap and its digests
        ['action.memmap', 'digests.json', 'meta.json', 'next', 'observation.memmap', 'step.memmap', 'traj_id.memmap']
        >>> bool((load_demonstrations(path) == demos).all())
        True
        >>> try:
        ...     save_demonstrations(demos, Path(folder.name))           # a folder that is not a pool is refused
        ... except FileExistsError:
        ...     print("refused")
        refused
        >>> folder.cleanup()
    """
    validate_demonstrations(td, **validate_kwargs)
    return atomic_directory(path, lambda tmp: td.memmap(prefix=str(tmp), num_threads=0), kind=POOL_KIND,
                            legacy_file=_POOL_LEGACY_FILE, overwrite=overwrite)


def _read_meta(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DemonstrationError(f"{path}: unreadable memmap metadata (truncated or corrupt?): {err}") from err


def check_memmap_files(path: str | Path, batch_shape: list | None = None) -> None:
    """Check a tensordict memmap directory before reading it: every ``meta.json`` parses, every
    tensor it lists has its ``<key>.memmap`` file with exactly ``prod(shape) * itemsize`` bytes, and
    every tensor's (and nested TensorDict's) shape starts with the batch shape (``batch_shape``: the
    enclosing folder's).

    ``TensorDict.load_memmap`` does not check sizes: it reads a short file's missing rows as zeros
    and grows the file back to its full size on disk, hiding the damage.

    Raises:
        DemonstrationError: naming the file and the expected vs actual bytes (or the metadata file).
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.exists():
        raise DemonstrationError(f"{path}: not a tensordict memmap directory (no meta.json)")
    meta = _read_meta(meta_path)
    batch = meta.get("shape")
    if not isinstance(batch, list) or (batch_shape is not None and batch[:len(batch_shape)] != batch_shape):
        raise DemonstrationError(f"{meta_path}: batch shape {batch!r}, expected a list starting with the enclosing "
                                 f"pool's {batch_shape} (meta.json edited or corrupt)")
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict" or (path / key / "meta.json").exists():
            check_memmap_files(path / key, batch)
            continue
        if "shape" not in entry or "dtype" not in entry:
            continue
        if list(entry["shape"])[:len(batch)] != batch:
            raise DemonstrationError(f"{meta_path}: '{key}' has shape {entry['shape']}, which does not start with "
                                     f"the batch shape {batch} (meta.json edited or corrupt)")
        dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
        if not isinstance(dtype, torch.dtype):
            raise DemonstrationError(f"{meta_path}: unknown dtype {entry['dtype']!r} for '{key}'")
        expected = math.prod(entry["shape"]) * torch.empty((), dtype=dtype).element_size()
        file = path / f"{key}.memmap"
        if not file.exists():
            raise DemonstrationError(f"{file}: missing (meta.json lists '{key}' with shape {entry['shape']})")
        actual = file.stat().st_size
        if actual != expected:
            raise DemonstrationError(f"{file}: {actual} bytes, expected {expected} for shape {entry['shape']} "
                                     f"{entry['dtype']} (truncated or corrupt pool)")


def _from_npz(path: Path) -> TensorDict:
    try:
        with np.load(path, allow_pickle=False) as data:
            files = set(data.files)
            missing = [k for k in NPZ_KEYS if k not in files and k not in _NPZ_OPTIONAL]
            if missing:
                raise DemonstrationError(f"{path}: the .npz file is missing the keys {missing} (see NPZ_KEYS)")
            arrays = {k: torch.as_tensor(data[k]) for k in NPZ_KEYS if k in files}
            scalars = [k for k, v in arrays.items() if v.ndim == 0]
            if scalars:
                raise DemonstrationError(f"{path}: {scalars} are 0-d arrays (one value); every key needs one "
                                         "row per transition, shape [N, ...]")
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as err:
        if isinstance(err, DemonstrationError):
            raise
        raise DemonstrationError(f"{path}: not a readable .npz file (truncated or corrupt?): "
                                 f"{type(err).__name__}: {err}") from err
    n = arrays["observation"].shape[0]
    for k, v in arrays.items():
        if v.shape[:1] != (n,):
            raise DemonstrationError(f"{path}: '{k}' has {v.shape[0] if v.ndim else 0} rows, 'observation' has {n}")
    for k in ("reward", "terminated", "truncated", "done"):
        if k in arrays and arrays[k].ndim == 1:
            arrays[k] = arrays[k].unsqueeze(-1)
    for k in ("terminated", "truncated", "done"):
        if k in arrays:
            flag = arrays[k]
            bad = (flag != 0) & (flag != 1)
            if bad.any():
                i = _first_index(bad)
                raise DemonstrationError(f"{path}: '{k}' must be boolean (or 0/1), row {i} is "
                                         f"{flag[i].reshape(-1)[0].item()} ({flag.dtype})")
            arrays[k] = flag.bool()
    if "done" not in arrays:
        arrays["done"] = arrays["terminated"] | arrays["truncated"]
    traj = arrays["traj_id"].reshape(-1)
    if traj.is_floating_point():
        bad = traj != traj.round()
        if bad.any():
            i = _first_index(bad)
            raise DemonstrationError(f"{path}: 'traj_id' must be integer-valued, row {i} is {traj[i].item()} "
                                     "(casting would merge trajectories)")
    arrays["traj_id"] = traj.long()
    if "step" not in arrays:
        arrays["step"] = _steps_from_traj(arrays["traj_id"])
    td = TensorDict({}, batch_size=[n])
    for k, v in arrays.items():
        td.set(NPZ_KEYS[k], v)
    return td


def load_demonstrations(
    path: str | Path,
    *,
    observation_spec: TensorSpec | None = None,
    action_spec: TensorSpec | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    chained: bool = True,
) -> TensorDictBase:
    """Load and validate a demonstration set: a tensordict memmap directory or an ``.npz`` file.

    A memmap directory is checked file by file against its ``meta.json`` (:func:`check_memmap_files`),
    then against its ``digests.json`` (every pool :func:`save_demonstrations` writes has one; a pool
    without one, written before digests existed or by other means, is checked for sizes only), and copied
    into memory, so the pool on disk is never written. With ``chained``, each row's next observation
    must be the following row's observation inside a trajectory (rows in time order).

    Raises:
        FileNotFoundError: nothing at ``path``.
        DemonstrationError: a file's digest differs, a file is unreadable or of the wrong size (the
            message names it), the data fails :func:`validate_demonstrations`, or rows do not chain.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl_qvirl.data import DemonstrationError, load_demonstrations, save_demonstrations
        >>> from torchrl_qvirl.envs import TabularEnv, gridworld_d2
        >>> exp = gridworld_d2()
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = save_demonstrations(exp.demonstrations, Path(folder.name) / "pool")
        >>> demos = load_demonstrations(path, action_spec=TabularEnv(exp.mdp).action_spec)   # checked, in memory
        >>> demos.batch_size, bool((demos["action"] == exp.demonstrations["action"]).all())
        (torch.Size([22]), True)
        >>> data = bytearray((path / "action.memmap").read_bytes())
        >>> data[0] ^= 1                                                # one flipped bit
        >>> _ = (path / "action.memmap").write_bytes(bytes(data))
        >>> try:
        ...     load_demonstrations(path)
        ... except DemonstrationError as err:
        ...     print("refused:", "action.memmap" in str(err))
        refused: True
        >>> folder.cleanup()
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no demonstrations at {path}")
    if path.is_dir():
        check_memmap_files(path)  # sizes first: a truncated file is named with its expected size
        try:
            verify_folder(path)
        except DigestError as err:
            raise DemonstrationError(str(err)) from None
        # copied into memory: no in-place op on the loaded pool can write the files
        td = TensorDict.load_memmap(str(path)).to_tensordict()
    elif path.suffix == ".npz":
        td = _from_npz(path)
    else:
        raise DemonstrationError(f"{path}: expected a tensordict memmap directory or an .npz file")
    validate_demonstrations(
        td, observation_spec=observation_spec, action_spec=action_spec,
        observation_key=observation_key, action_key=action_key,
    )
    if chained:
        _check_chaining(td, observation_key, path)
    return td


def sample_trajectories(td: TensorDictBase, num_trajectories: int, seed: int) -> TensorDictBase:
    """Draw ``num_trajectories`` distinct trajectories uniformly without replacement (seeded), as
    the paper draws 1, 3, 7, 10, 15 trajectories from a pool. Rows keep their original order.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.data import sample_trajectories, trajectory_ids
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations                       # 5 runs
        >>> two = sample_trajectories(demos, 2, seed=0)
        >>> trajectory_ids(two).tolist(), two.batch_size                # two whole runs, in their original order
        ([0, 4], torch.Size([8]))
        >>> torch.equal(sample_trajectories(demos, 2, seed=0)["traj_id"], two["traj_id"])   # seeded
        True
    """
    ids = trajectory_ids(td)
    if not 1 <= num_trajectories <= ids.numel():
        raise DemonstrationError(
            f"cannot draw {num_trajectories} trajectories from a pool of {ids.numel()}"
        )
    generator = torch.Generator().manual_seed(seed)
    chosen = ids[torch.randperm(ids.numel(), generator=generator)[:num_trajectories]]
    mask = torch.isin(td.get("traj_id").reshape(-1), chosen)
    return td[mask]


def concat_rollouts(rollouts: Sequence[TensorDictBase], start_traj_id: int = 0) -> TensorDict:
    """Concatenate single-trajectory rollouts ``[T_i]`` into the demonstration layout, numbering
    ``traj_id`` from ``start_traj_id`` and ``step`` from 0.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.data import concat_rollouts, validate_demonstrations
        >>> from torchrl_qvirl.envs import TabularEnv, gridworld_d2
        >>> env = TabularEnv(gridworld_d2().mdp)
        >>> _ = torch.manual_seed(0)
        >>> rollouts = [env.rollout(50) for _ in range(2)]              # two episodes, each ending with done
        >>> pool = validate_demonstrations(concat_rollouts(rollouts))
        >>> pool.batch_size[0] == sum(r.batch_size[0] for r in rollouts), pool["traj_id"].unique().tolist()
        (True, [0, 1])
        >>> pool["step"][:3].tolist()
        [0, 1, 2]
    """
    out = []
    for i, r in enumerate(rollouts):
        r = r.clone(False)
        t = r.batch_size[0]
        r.set("traj_id", torch.full((t,), start_traj_id + i, dtype=torch.long))
        r.set("step", torch.arange(t))
        out.append(r)
    return torch.cat(out, 0)


def transitions_to_pool(td: TensorDictBase, traj_key: NestedKey = ("collector", "traj_ids")) -> TensorDict:
    """Collected transitions ``[N]`` (e.g. a replay buffer's storage, in collection order) as a
    demonstration pool: the complete trajectories (ending with ``("next", "done")``), in the order they
    began, ``traj_id`` renumbered from 0 and ``step`` from 0 within each; the keys of :data:`REQUIRED_KEYS`.

    Rows are grouped by ``traj_key`` (a TorchRL collector's trajectory ids) and, within one id, in storage
    order, split where a trajectory ends (done) or where the observations stop chaining
    (``next.observation`` of a row is not the next row's ``observation``): a collector restarted from a
    checkpoint numbers its trajectories from 0 again, so one id can name a trajectory of each process.
    A piece that does not end with done (cut by the end of a process or of the collection) is dropped.
    (TorchRL's ``split_trajectories`` groups by the id's value alone, so it would merge such trajectories.)

    Examples:
        >>> from torchrl_qvirl.data import transitions_to_pool
        >>> from torchrl_qvirl.envs import gridworld_d2
        >>> demos = gridworld_d2().demonstrations
        >>> collected = demos[:10].exclude("traj_id", "step")           # runs 0 and 1 (4 rows each), 2 rows of run 2
        >>> _ = collected.set(("collector", "traj_ids"), demos["traj_id"][:10])  # as a TorchRL collector numbers them
        >>> pool = transitions_to_pool(collected)                       # the unfinished run is dropped
        >>> pool["traj_id"].tolist(), pool["step"].tolist()
        ([0, 0, 0, 0, 1, 1, 1, 1], [0, 1, 2, 3, 0, 1, 2, 3])
    """
    if td.batch_dims != 1 or td.batch_size[0] == 0:
        raise DemonstrationError(f"transitions must be a non-empty [N] TensorDict, got batch_size={tuple(td.batch_size)}")
    ids = td.get(traj_key, default=None)
    if ids is None:
        raise DemonstrationError(f"transitions have no {traj_key!r} entry to group trajectories by")
    ids = ids.reshape(-1)
    order = torch.sort(ids, stable=True).indices  # rows of one id together, each id's rows in storage order
    sorted_ids, done = ids[order], td.get(("next", "done")).reshape(-1)[order]
    chained = _chains(td.get("observation")[order], td.get(("next", "observation"))[order])
    starts = torch.ones_like(done)
    starts[1:] = (sorted_ids[1:] != sorted_ids[:-1]) | done[:-1] | ~chained
    counts = torch.bincount(torch.cumsum(starts.long(), 0) - 1)
    pieces, complete = torch.split(order, counts.tolist()), done[torch.cumsum(counts, 0) - 1]
    keys = [k for k in REQUIRED_KEYS if k not in ("traj_id", "step")]
    rollouts = [td[pieces[i]].select(*keys) for i in torch.argsort(order[starts]).tolist() if complete[i]]
    if not rollouts:
        raise DemonstrationError("no complete trajectory (ending with done) among the transitions")
    return concat_rollouts(rollouts)
