"""The main job's console: no warning the library causes, no dependency notice about parts it does not use."""
from __future__ import annotations

import subprocess
import sys
import warnings

import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import GymEnv

from torchrl_qvirl import ContrastActions, QVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.objectives import BCLoss
from torchrl_qvirl.trainers.online import OnlineConfig, train_online

ADROIT_NOTICE = "AdroitHandRelocateDense-v1"


def _stderr_of(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stderr


def test_gymnasium_robotics_notice_dropped_by_importing_the_library():
    assert ADROIT_NOTICE in _stderr_of("import gymnasium")  # the dependency prints it on its own
    assert ADROIT_NOTICE not in _stderr_of("import torchrl_qvirl, gymnasium")


def test_bc_loss_constructs_without_warnings():
    actor = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        BCLoss(actor, loss_function="l2")


def test_online_collection_warns_nothing():
    env = GymEnv("Pendulum-v1")
    env.set_seed(0)
    demos = env.rollout(20).reshape(-1)
    demos["traj_id"] = torch.zeros(20, dtype=torch.long)
    encoder = QVIRLEncoder.mlp(3, None, action_dim=1, num_cells=(8,))
    loss = QVIRLLoss(encoder, contrast=ContrastActions(action_spec=env.action_spec, num_contrast_actions=4),
                     num_expert=20)
    replay = QVIRLReplay(demos, online_capacity=100, batch_size=4, kl_batch_size=4, seed=0)
    actor = QVIRLActor(encoder, spec=env.action_spec, num_candidates=4)
    cfg = OnlineConfig(iterations=2, collect_every=1, frames_per_collect=10, log_every=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        stats = train_online(loss, replay, lambda: GymEnv("Pendulum-v1"), actor, cfg, progress=False)
    assert stats["online_frames"] == 20
    assert [str(w.message)[:120] for w in caught if issubclass(w.category, (FutureWarning, UserWarning))] == []
