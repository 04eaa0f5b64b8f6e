"""Saving and loading a trained QVIRL posterior: one directory that rebuilds an identical model.

A saved model is the :class:`~torchrl_qvirl.objectives.QVIRLLoss` (it holds everything the posterior
needs: the encoder and its observation statistics, the kernel, α, γ, the reward prior, the action box,
the sampling settings of App. B.3) plus the env's observation/action specs and the versions::

    <dir>/model.json       format version, library / torch / torchrl versions, the encoder's
                           build_config, the loss's constructor arguments (its ContrastActions as
                           one "contrast" entry, the box as a spec summary), the kernel, the specs,
                           user metadata (human-readable)
    <dir>/state_dict.pt    the loss's state_dict (encoder parameters, standardizer statistics,
                           kernel, dataset sizes, tensor priors and dynamics)
    <dir>/init_tensors.pt  tensor constructor arguments (known dynamics, tensor priors, per-coordinate
                           face probabilities), so the rebuilt loss has the same buffers
    <dir>/digests.json     the SHA-256 of the three files (model.json also records those of the two
                           tensor files, so another model's state_dict.pt is refused)

``torch.save`` of the whole module would pickle code paths instead; this format loads with
``torch.load(weights_only=True)``. The directory is written atomically (a crash leaves the previous
save whole), and only over a saved model (a folder of other files, or a file, is refused). A model
saved before digests existed (no ``digests.json``, no ``files_sha256``) loads unverified; one saved with
the continuous-action settings as flat constructor arguments (``action_spec``, ``num_contrast_actions``, ...
in model.json's ``"loss"``) loads into the same :class:`~torchrl_qvirl.objectives.ContrastActions`. Not saved: a
``proposal`` policy (trained by its own loss; pass it again), callable priors other than the library's
(``StatePrior``, ``TiedStatePriorCovariance``; a clear error says so).
"""
from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec

from torchrl_qvirl.modules.encoder import QVIRLEncoder
from torchrl_qvirl.modules.kernels import RBFKernel
from torchrl_qvirl.objectives.contrast_actions import ContrastActions
from torchrl_qvirl.objectives.qvirl import QVIRLLoss
from torchrl_qvirl.record.atomic import atomic_directory
from torchrl_qvirl.record.digests import DigestError, file_sha256, verify_folder

__all__ = ["save_model", "load_model", "FORMAT_VERSION", "ModelSpecError"]

#: Version of the on-disk layout; :func:`load_model` refuses others.
FORMAT_VERSION = 1
MODEL_KIND = "model"
MODEL_FILE, STATE_FILE, INIT_FILE = "model.json", "state_dict.pt", "init_tensors.pt"
#: The model.json entries load_model reads.
_REQUIRED_ENTRIES = ("encoder", "kernel", "loss", "tensor_keys", "specs", "metadata")
#: The loss's constructor argument holding its continuous-action settings (App. B.3).
CONTRAST = "contrast"
#: How many mismatched weights an architecture error lists.
_MAX_SHOWN = 5


class ModelSpecError(ValueError):
    """A saved model does not fit the env it is loaded for (observation or action spec).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_qvirl import ModelSpecError, QVIRLEncoder, QVIRLLoss, load_model, save_model
        >>> folder = tempfile.TemporaryDirectory()
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.99, num_expert=100)
        >>> path = save_model(Path(folder.name) / "model", loss, env=GymEnv("CartPole-v1"))
        >>> try:
        ...     load_model(path, env=GymEnv("Acrobot-v1"))               # 6 observations, 3 actions
        ... except ModelSpecError as err:
        ...     print(isinstance(err, ValueError), err)
        True the env's observation spec does not match the saved model's: shape [6] vs [4]; low ...
        >>> folder.cleanup()
    """


def _versions() -> dict:
    import torchrl

    import torchrl_qvirl

    return {"torchrl_qvirl": torchrl_qvirl.__version__, "torch": torch.__version__, "torchrl": torchrl.__version__}


def _jsonable_key(key):
    return list(key) if isinstance(key, tuple) else key


def _key_from_json(key):
    return tuple(key) if isinstance(key, list) else key


def spec_summary(spec: TensorSpec | None, batch_dims: int = 0) -> dict | None:
    """What :func:`load_model` compares: kind, shape of one item (the first ``batch_dims`` dims, a
    batched env's, dropped), dtype, and ``n`` (discrete) or the box."""
    if spec is None:
        return None
    space = getattr(spec, "space", None)
    out: dict[str, Any] = {"kind": type(spec).__name__, "shape": list(spec.shape)[batch_dims:],
                           "dtype": str(spec.dtype).replace("torch.", "")}
    if isinstance(spec, (Categorical, OneHot)):
        out["n"] = int(space.n)
    elif hasattr(space, "low"):
        low, high = space.low.reshape(-1, space.low.shape[-1])[0], space.high.reshape(-1, space.high.shape[-1])[0]
        out["low"], out["high"] = low.tolist(), high.tolist()
    return out


def _spec_from_summary(summary: dict | None) -> TensorSpec | None:
    if summary is None:
        return None
    dtype = getattr(torch, summary["dtype"])
    if summary["kind"] in ("Categorical", "OneHot"):
        cls = Categorical if summary["kind"] == "Categorical" else OneHot
        return cls(summary["n"], shape=summary["shape"], dtype=dtype)
    if "low" in summary and not summary["kind"].startswith("Unbounded"):  # an Unbounded spec's box is ±finfo.max
        return Bounded(torch.tensor(summary["low"], dtype=dtype), torch.tensor(summary["high"], dtype=dtype),
                       shape=summary["shape"][-1:], dtype=dtype)
    from torchrl.data import Unbounded

    return Unbounded(shape=summary["shape"], dtype=dtype)


def _env_summaries(env, observation_key) -> tuple[dict, dict]:
    """Summaries of ``env``'s observation spec (at ``observation_key``) and action spec, per item."""
    dims = len(env.batch_size)
    try:
        obs = env.observation_spec[observation_key]
    except KeyError:
        raise ModelSpecError(f"the env has no observation {observation_key!r} (the encoder reads it); "
                             f"its observations: {list(env.observation_spec.keys(True, True))}") from None
    return spec_summary(obs, dims), spec_summary(env.action_spec, dims)


def _saved_callables() -> dict:
    """The library's callable priors that :func:`save_model` can save (they have ``saved_form()``)."""
    from torchrl_qvirl.trainers.tabular import StatePrior, TiedStatePriorCovariance

    return {cls.__name__: cls for cls in (StatePrior, TiedStatePriorCovariance)}


def _contrast_to_json(contrast: ContrastActions | None) -> tuple[dict | None, dict]:
    """A loss's :class:`ContrastActions` as (JSON-able fields, tensors keyed ``contrast.<field>``): the box
    as its spec summary, no ``proposal`` (trained by its own loss, not part of the posterior), so no
    proposed contrasts; None for a discrete-action loss."""
    if contrast is None:
        return None, {}
    plain, tensors = {}, {}
    for field in fields(ContrastActions):
        value = getattr(contrast, field.name)
        if field.name == "action_spec":
            plain[field.name] = spec_summary(value)
        elif field.name == "proposal":
            continue
        elif isinstance(value, torch.Tensor):
            tensors[f"{CONTRAST}.{field.name}"] = value.detach().cpu().clone()
        else:
            plain[field.name] = value
    plain["num_proposed_contrast"] = 0  # the proposal is not saved
    return plain, tensors


def _contrast_from_json(args: dict, tensors: dict) -> ContrastActions | None:
    """The :class:`ContrastActions` of a saved loss, taken out of ``args`` (model.json's ``"loss"``) and
    ``tensors`` (init_tensors.pt). A model saved with the settings as flat constructor arguments
    (``action_spec``, ``num_contrast_actions``, ... beside ``gamma``; a tensor ``contrast_boundary_prob``
    under its own name) is read the same way; its ``action_spec`` None was a discrete-action loss."""
    names = [field.name for field in fields(ContrastActions)]
    if CONTRAST in args:
        saved = args.pop(CONTRAST)
        group = {**(saved or {}), **{name: tensors.pop(f"{CONTRAST}.{name}") for name in names
                                     if f"{CONTRAST}.{name}" in tensors}}
    else:  # the flat layout
        saved = args.get("action_spec")
        group = {name: args.pop(name) for name in names if name in args}
        group |= {name: tensors.pop(name) for name in names if name in tensors}
    if saved is None:
        return None
    group.pop("proposal", None)
    group["action_spec"] = _spec_from_summary(group["action_spec"])
    return ContrastActions(**group)


def _split_init_args(args: dict) -> tuple[dict, dict]:
    """The loss's constructor arguments as (JSON-able, tensors); unsupported ones raise."""
    plain, tensors = {}, {}
    known = _saved_callables()
    for name, value in args.items():
        if name == CONTRAST:
            plain[name], parts = _contrast_to_json(value)
            tensors.update(parts)
        elif isinstance(value, torch.Tensor):
            tensors[name] = value.detach().cpu().clone()
        elif type(value).__name__ in known and isinstance(value, known[type(value).__name__]):
            parts, numbers = value.saved_form()
            plain[name] = {"callable": type(value).__name__, "numbers": numbers, "tensors": sorted(parts)}
            tensors.update({f"{name}.{k}": v.detach().cpu().clone() for k, v in parts.items()})
        elif callable(value):
            raise TypeError(f"save_model: the loss's {name} is a callable ({value!r}), which cannot be saved; "
                            f"use a number or a tensor, or save the state_dict yourself")
        else:
            plain[name] = value
    return plain, tensors


def save_model(
    path: str | Path,
    loss: QVIRLLoss,
    *,
    env=None,
    observation_spec: TensorSpec | None = None,
    action_spec: TensorSpec | None = None,
    metadata: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Save a trained :class:`QVIRLLoss` (its encoder, kernel, hyper-parameters, observation statistics)
    with the env's specs into directory ``path`` (atomically). Specs come from ``env`` or are given;
    ``metadata`` (JSON-able) is stored as is. A saved model at ``path`` is replaced; anything else
    there (a regular file, a folder of other files) raises ``FileExistsError`` unless ``overwrite=True``.
    Returns the directory.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, load_model, save_model
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.99, num_expert=100)
        >>> folder = tempfile.TemporaryDirectory()
        >>> path = save_model(Path(folder.name) / "model", loss, env=GymEnv("CartPole-v1"), metadata={"seed": 0})
        >>> sorted(p.name for p in path.iterdir())
        ['digests.json', 'init_tensors.pt', 'model.json', 'state_dict.pt']
        >>> obs = TensorDict(observation=torch.randn(3, 4), batch_size=[3])
        >>> torch.equal(load_model(path).encoder_network(obs.clone())["q_loc"], loss.encoder_network(obs)["q_loc"])
        True
        >>> folder.cleanup()
    """
    if not isinstance(loss, QVIRLLoss):
        raise TypeError(f"save_model expects a QVIRLLoss, got {type(loss).__name__}")
    encoder = loss.encoder_network
    build = getattr(encoder, "build_config", None)
    if build is None or ("activation" in build and build["activation"] is None):
        raise TypeError("save_model rebuilds the encoder from QVIRLEncoder.mlp / QVIRLEncoder.tabular (with a built-in "
                        "activation); this encoder wraps a custom module: save loss.state_dict() yourself")
    if type(loss.kernel) is not RBFKernel:
        raise TypeError(f"save_model supports the RBFKernel, got {type(loss.kernel).__name__}")
    obs_key = build["observation_key"]
    if env is not None:
        obs_summary, action_summary = _env_summaries(env, obs_key)
    else:
        obs_summary, action_summary = spec_summary(observation_spec), spec_summary(action_spec)
    init_args, init_tensors = _split_init_args(loss._init_args)
    init_args["num_expert"], init_args["num_kl"] = loss.num_expert, loss.num_kl
    config = {
        "format_version": FORMAT_VERSION,
        "versions": _versions(),
        "encoder": {k: _jsonable_key(v) if k.endswith("_key") else v for k, v in build.items()},
        "encoder_keys": {"in_keys": [_jsonable_key(k) for k in encoder.in_keys],
                         "out_keys": [_jsonable_key(k) for k in encoder.out_keys]},
        "kernel": {"class": "RBFKernel", "learnable": isinstance(loss.kernel.log_lengthscale, torch.nn.Parameter)},
        "loss": init_args,
        "tensor_keys": {k: _jsonable_key(v) for k, v in loss.tensor_keys.__dict__.items()},
        "specs": {"observation": obs_summary, "action": action_summary},
        "metadata": metadata or {},
    }
    try:
        json.dumps(config)
    except TypeError as err:
        raise TypeError(f"save_model: metadata or a hyper-parameter is not JSON-serialisable ({err})") from None
    state = {k: v.detach().cpu().clone() for k, v in loss.state_dict().items()}

    def fill(folder: Path) -> None:
        torch.save(state, folder / STATE_FILE)
        torch.save(init_tensors, folder / INIT_FILE)
        # the tensors' digests identify this model's weights: another model's state_dict.pt is refused
        config["files_sha256"] = {name: file_sha256(folder / name) for name in (STATE_FILE, INIT_FILE)}
        (folder / MODEL_FILE).write_text(json.dumps(config, indent=1))

    return atomic_directory(path, fill, kind=MODEL_KIND, legacy_file=MODEL_FILE, overwrite=overwrite)


def _read(path: Path) -> dict:
    """model.json, parsed and checked for its entries, then every file checked against digests.json
    (when there is one): a damaged model.json is named for what is wrong with it."""
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no saved model (a directory made by save_model)")
    meta = path / MODEL_FILE
    if not meta.exists():
        raise FileNotFoundError(f"{meta}: missing (not a directory made by save_model?)")
    try:
        config = json.loads(meta.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{meta}: not valid JSON ({err}); the save is damaged") from None
    if not isinstance(config, dict):
        raise ValueError(f"{meta}: not a JSON object; the save is damaged")
    version = config.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(f"{meta}: format version {version!r}, this library reads {FORMAT_VERSION}")
    missing = [k for k in _REQUIRED_ENTRIES if k not in config]
    if missing:
        raise ValueError(f"{meta}: no {missing} entries (edited, or not written by save_model); the save is damaged")
    verify_folder(path)
    return config


def _load_tensors(path: Path, config: dict, map_location) -> dict:
    """``torch.load`` of one tensor file, checked against the digest model.json recorded for it."""
    expected = config.get("files_sha256", {}).get(path.name)
    if expected is not None and file_sha256(path) != expected:
        raise DigestError(f"{path}: SHA-256 differs from the one {path.parent / MODEL_FILE} recorded for it "
                          "(damaged, or another model's file)")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 -- truncated, empty or not a torch file: say which
        raise ValueError(f"{path}: unreadable ({type(err).__name__}: {err}); the save is damaged") from None


def _load_weights(loss: QVIRLLoss, state: dict, path: Path) -> None:
    """``loss.load_state_dict(state)``, refusing weights whose shapes differ from the architecture
    model.json describes (tensordict's in-place write error would name neither the file nor the weights)."""
    expected = loss.state_dict()
    problems = [f"'{k}' {list(state[k].shape)} vs {list(v.shape)}" for k, v in expected.items()
                if k in state and isinstance(v, torch.Tensor) and isinstance(state[k], torch.Tensor)
                and state[k].shape != v.shape]
    if problems:
        shown = "; ".join(problems[:_MAX_SHOWN]) + (f"; and {len(problems) - _MAX_SHOWN} more"
                                                      if len(problems) > _MAX_SHOWN else "")
        raise ValueError(f"{path}: weights of another architecture than {path.parent / MODEL_FILE} describes "
                         f"(saved vs expected shapes: {shown})")
    try:
        loss.load_state_dict(state)
    except Exception as err:  # noqa: BLE001 -- missing or unexpected weights: name the file
        raise ValueError(f"{path}: does not fit the model {path.parent / MODEL_FILE} describes "
                         f"({type(err).__name__}: {err})") from None


def _compare(what: str, saved: dict | None, got: dict) -> None:
    if saved is None:
        return
    problems = []
    if got["kind"] != saved["kind"]:
        problems.append(f"kind {got['kind']} vs {saved['kind']}")
    if got["shape"] != saved["shape"]:
        problems.append(f"shape {got['shape']} vs {saved['shape']}")
    if got["dtype"] != saved["dtype"]:
        problems.append(f"dtype {got['dtype']} vs {saved['dtype']}")
    for field in ("n", "low", "high"):
        if field in saved and got.get(field) != saved[field]:
            problems.append(f"{field} {got.get(field)} vs {saved[field]}")
    if problems:
        raise ModelSpecError(f"the env's {what} spec does not match the saved model's: " + "; ".join(problems))


def load_model(path: str | Path, *, env=None, map_location: str | torch.device = "cpu") -> QVIRLLoss:
    """Rebuild the :class:`QVIRLLoss` saved by :func:`save_model` (outputs equal the saved model's).

    With ``env``, its observation spec (at the encoder's observation key) and action spec must match
    the saved ones (kind, shape, dtype, number of actions or box), else :class:`ModelSpecError`.
    The saved specs and metadata are on the returned loss as ``loss.saved_specs`` (``{"observation",
    "action"}`` TorchRL specs or None) and ``loss.saved_metadata``.

    Raises:
        DigestError: a file differs from its digest in ``digests.json`` or ``model.json`` (damaged,
            edited, or another model's weights); the message names the file.
        ValueError: ``model.json`` misses entries, a tensor file is unreadable, or the weights do not fit
            the architecture ``model.json`` describes.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, load_model, save_model
        >>> env = GymEnv("CartPole-v1")
        >>> folder = tempfile.TemporaryDirectory()
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16,)), gamma=0.99, num_expert=100, prior_scale=2.0)
        >>> path = save_model(Path(folder.name) / "model", loss, env=env, metadata={"env": "CartPole-v1"})
        >>> back = load_model(path, env=env)                            # the env's specs are checked
        >>> type(back).__name__, back.saved_metadata, back.saved_specs["action"].space.n
        ('QVIRLLoss', {'env': 'CartPole-v1'}, 2)
        >>> all(torch.equal(a, b) for a, b in zip(back.state_dict().values(), loss.state_dict().values()))
        True
        >>> folder.cleanup()
    """
    path = Path(path)
    config = _read(path)
    specs = config["specs"]
    obs_key = _key_from_json(config["encoder"]["observation_key"])
    if env is not None:
        obs_summary, action_summary = _env_summaries(env, obs_key)
        _compare("observation", specs["observation"], obs_summary)
        _compare("action", specs["action"], action_summary)
    build = {k: _key_from_json(v) if k.endswith("_key") else v for k, v in config["encoder"].items()}
    encoder = QVIRLEncoder.from_build_config(build)
    args = dict(config["loss"])
    tensors = _load_tensors(path / INIT_FILE, config, map_location)
    args[CONTRAST] = _contrast_from_json(args, tensors)
    known = _saved_callables()
    for name, value in list(args.items()):
        if isinstance(value, dict) and "callable" in value:  # a library prior saved by its tensors
            parts = {k: tensors.pop(f"{name}.{k}") for k in value["tensors"]}
            args[name] = known[value["callable"]](**parts, **value["numbers"])
    args.update(tensors)
    loss = QVIRLLoss(encoder, kernel=RBFKernel(learnable=config["kernel"]["learnable"]), **args)
    loss.set_keys(**{k: _key_from_json(v) for k, v in config["tensor_keys"].items()})
    state = _load_tensors(path / STATE_FILE, config, map_location)
    _load_weights(loss, state, path / STATE_FILE)
    loss.saved_specs = {k: _spec_from_summary(v) for k, v in specs.items()}
    loss.saved_metadata = config["metadata"]
    return loss.to(map_location)
