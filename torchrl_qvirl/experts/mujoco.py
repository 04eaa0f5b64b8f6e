"""SAC expert policies for the MuJoCo tasks of Table 1 (Sec. 4.2): build, save, load.

The expert is a TorchRL ``ProbabilisticActor``: an MLP (ReLU) on ``"observation"`` → ``NormalParamExtractor``
→ ``TanhNormal`` bounded by the action spec; its deterministic mode (tanh of the mean) is the expert's action.
Trained by ``recipes/train_expert.py`` (:func:`~torchrl_qvirl.trainers.sac.train_sac`).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.record.atomic import atomic_torch_save

__all__ = ["make_sac_actor", "save_sac_expert", "load_sac_expert"]

CHECKPOINT_FORMAT = "torchrl_qvirl.sac_expert/1"


def make_sac_actor(env_name: str, num_cells: Sequence[int] = (256, 256)) -> ProbabilisticActor:
    """The SAC policy of ``env_name``: ``[*B, obs] → TanhNormal`` over the env's action box."""
    info = check_mujoco_env_name(env_name)
    spec = make_mujoco_env(env_name).action_spec
    net = nn.Sequential(MLP(in_features=info.obs_dim, out_features=2 * info.action_dim, num_cells=list(num_cells),
                            activation_class=nn.ReLU), NormalParamExtractor())
    module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
                              distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
                              return_log_prob=False)


def save_sac_expert(actor: ProbabilisticActor, path: str | Path, metadata: dict) -> Path:
    """``{"format", "state_dict", "metadata"}`` at ``path`` (atomically); ``metadata`` needs
    ``env_name`` and ``num_cells``."""
    missing = {"env_name", "num_cells"} - set(metadata)
    if missing:
        raise ValueError(f"save_sac_expert: metadata lacks {sorted(missing)}")
    return atomic_torch_save({"format": CHECKPOINT_FORMAT, "state_dict": actor.state_dict(), "metadata": dict(metadata)},
                             Path(path))


def load_sac_expert(path: str | Path, *, return_metadata: bool = False):
    """The actor saved by :func:`save_sac_expert` (in eval mode)."""
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a SAC expert checkpoint ({CHECKPOINT_FORMAT})")
    meta = state["metadata"]
    actor = make_sac_actor(meta["env_name"], num_cells=meta["num_cells"])
    actor.load_state_dict(state["state_dict"])
    actor.eval()
    return (actor, meta) if return_metadata else actor
