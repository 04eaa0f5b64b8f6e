"""TorchRL conventions a user relies on: renamed keys reach every read, tensors move with the
module, TorchRL's spellings, one rule for continuous actions, no global plotting state."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, DiscreteQVIRLActor, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.modules.action_box import scores_state_action_pairs
from torchrl_qvirl.objectives.avril import AVRILLoss

OBS, ACT = 3, 3


def _transitions(n=8, key="action"):
    gen = torch.Generator().manual_seed(0)
    return TensorDict({"observation": torch.randn(n, OBS, generator=gen), key: torch.randint(ACT, (n,), generator=gen),
                       "next": TensorDict(observation=torch.randn(n, OBS, generator=gen),
                                          terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n])},
                      batch_size=[n])


def test_renamed_action_key_reaches_the_prior_callables():
    seen = []

    def prior_scale(points):
        seen.append(set(points.keys()))
        return 1.0 + 0.1 * points["act"].float()  # reads the renamed action

    loss = QVIRLLoss(QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,)), prior_scale=prior_scale)
    loss.set_keys(action="act")
    out = loss(_transitions(key="act"))
    assert torch.isfinite(out["loss_kl"])
    assert seen and all("act" in keys and "action" not in keys for keys in seen)


def test_renamed_action_key_reaches_the_known_dynamics_points():
    transition = torch.softmax(torch.randn(4, 2, 4), -1)
    loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(8,)), transition=transition,
                     terminal=torch.zeros(4, dtype=torch.bool), state_observations=torch.eye(4))
    loss.set_keys(action="act")
    points, *_ = loss.tabular_rewards()
    assert "act" in points.keys() and "action" not in points.keys()
    torch.testing.assert_close(points["act"], torch.arange(2).repeat(4))


def test_tensor_priors_are_buffers_that_move_with_the_module():
    loc, scale = torch.tensor([0.5]), torch.tensor([2.0])
    loss = QVIRLLoss(QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,)), prior_loc=loc, prior_scale=scale)
    buffers = dict(loss.named_buffers())
    assert {"prior_loc", "prior_scale"} <= set(buffers)
    loss = loss.to(torch.float64)
    assert loss.prior_scale.dtype == torch.float64  # .to() reached it: it is part of the module
    assert loss.prior_scale is not scale  # a copy: changing the caller's tensor does not change the loss
    numbers = QVIRLLoss(QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,)), prior_scale=3.0)
    assert "prior_scale" not in dict(numbers.named_buffers()) and numbers.prior_scale == 3.0


def test_torchrl_one_hot_spelling_is_accepted():
    enc = QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,))
    assert QVIRLLoss(enc, action_space="one-hot").action_space == "one_hot"
    actor = DiscreteQVIRLActor(enc, action_space="one-hot")
    out = actor(TensorDict(observation=torch.randn(5, OBS), batch_size=[5]))
    assert out["action"].shape == (5, ACT)
    with pytest.raises(ValueError, match="action_space must be 'categorical', 'one_hot'"):
        QVIRLLoss(enc, action_space="onehotx")


def test_declared_target_parameters_are_present_detached_views():
    """TorchRL declares ``target_<net>_params``; with no target network they are detached views of the
    trained parameters (present, equal, without gradient), and constructing the loss warns nothing."""
    import warnings

    from torchrl_qvirl.modules.baselines import make_avril_networks

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss = QVIRLLoss(QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,)))
        avril = AVRILLoss(*make_avril_networks(OBS, ACT, num_cells=(8,)))
    pairs = [(loss, "encoder_network")] + [(avril, "q_network"), (avril, "reward_network")]
    for module, name in pairs:
        params, target = getattr(module, f"{name}_params"), getattr(module, f"target_{name}_params")
        for key, value in params.items(True, True):
            assert not target.get(key).requires_grad
            torch.testing.assert_close(target.get(key), value.detach())
    assert not [name for name, _ in loss.named_parameters() if "target" in name]


def test_one_rule_for_continuous_actions():
    q_sa = TensorDictModule(nn.Linear(OBS + 2, 1), in_keys=["sa"], out_keys=["state_action_value"])
    assert not scores_state_action_pairs(q_sa)
    q_sa.in_keys = ["observation", "action"]
    assert scores_state_action_pairs(q_sa)
    assert scores_state_action_pairs(QVIRLEncoder.mlp(OBS, None, action_dim=2, num_cells=(8,)))
    assert not scores_state_action_pairs(QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,)))
    # AVRIL: a Q-network over (s, a) is continuous and needs the action box, as QVIRL's encoder does
    q_net = TensorDictModule(lambda o, a: torch.cat([o, a], -1).sum(-1, keepdim=True), in_keys=["observation", "action"],
                             out_keys=["state_action_value"])
    r_net = TensorDictModule(nn.Linear(OBS, 2), in_keys=["observation"], out_keys=["reward_loc_raw"])
    with pytest.raises(ValueError, match="needs action_spec=Bounded"):
        AVRILLoss(q_net, r_net)
    with pytest.raises(ValueError, match="a continuous-action encoder"):
        QVIRLLoss(QVIRLEncoder.mlp(OBS, None, action_dim=2, num_cells=(8,)))
    assert AVRILLoss(q_net, r_net, contrast=ContrastActions(action_spec=Bounded(-1.0, 1.0, shape=(2,)))).continuous


def test_plots_need_no_pyplot_and_leave_the_backend_alone(tmp_path):
    code = f"""
import sys, matplotlib
before = dict.__getitem__(matplotlib.rcParams, "backend")  # get_backend() would import pyplot itself
from torchrl_qvirl.paper import plot_safety_table
row = {{"mean_reward": 1.0, "sem_reward": 0.1, "mean_cost": 2.0, "sem_cost": 0.2}}
plot_safety_table({{"QVIRL-mean": row, "BC": row}}, {str(tmp_path / 'p.png')!r}, title="t")
assert "matplotlib.pyplot" not in sys.modules, "pyplot imported"
assert dict.__getitem__(matplotlib.rcParams, "backend") == before
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("kl", ["meanfield", "full"])
def test_qvirl_reduction_like_bc_loss(kl):
    """reduction='sum' is B_E times 'mean'; 'none' gives per-row terms whose sums are 'sum'."""
    from torchrl_qvirl import QVIRLEncoder, QVIRLLoss

    torch.manual_seed(0)
    n = 6
    td = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)),
                    next=TensorDict(observation=torch.randn(n, 4), terminated=torch.zeros(n, 1, dtype=torch.bool),
                                    batch_size=[n]), batch_size=[n])
    batch = TensorDict(expert=td, kl=td[:4].clone(), batch_size=[])
    encoder = QVIRLEncoder.mlp(4, 2, num_cells=(8,))
    outs = {}
    for reduction in (["mean", "sum", "none"] if kl == "meanfield" else ["mean", "sum"]):
        loss = QVIRLLoss(encoder, kl=kl, num_expert=100, num_kl=50, reduction=reduction)
        outs[reduction] = loss(batch)
    for key in ("loss_likelihood", "loss_kl"):
        torch.testing.assert_close(outs["sum"][key], outs["mean"][key] * n)
        if kl == "meanfield":
            assert outs["none"][key].shape == ((n,) if key == "loss_likelihood" else (4,))
            torch.testing.assert_close(outs["none"][key].sum(), outs["sum"][key])
    if kl == "full":
        with pytest.raises(ValueError, match="reduction='none' needs per-point KL"):
            QVIRLLoss(encoder, kl="full", reduction="none")
    with pytest.raises(ValueError, match="reduction must be"):
        QVIRLLoss(encoder, reduction="avg")


def test_avril_reduction_like_bc_loss():
    from torchrl_qvirl.modules.baselines import make_avril_networks
    from torchrl_qvirl.objectives import AVRILLoss, add_next_action

    torch.manual_seed(0)
    n = 5
    td = add_next_action(TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)),
                                    traj_id=torch.zeros(n, dtype=torch.long),
                                    next=TensorDict(observation=torch.randn(n, 4), terminated=torch.zeros(n, 1, dtype=torch.bool),
                                                    done=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
                                    batch_size=[n]))
    q, r = make_avril_networks(4, 2, num_cells=(8,))
    outs = {red: AVRILLoss(q, r, reduction=red)(td) for red in ("mean", "sum", "none")}
    for key in ("loss_likelihood", "loss_kl", "loss_td"):
        torch.testing.assert_close(outs["sum"][key], outs["mean"][key] * n)
        assert outs["none"][key].shape == (n,)
        torch.testing.assert_close(outs["none"][key].sum(), outs["sum"][key])
