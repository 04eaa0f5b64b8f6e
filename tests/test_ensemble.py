"""VmappedLoss: K members trained in one vmapped step match K separately trained losses (outputs,
parameters after Adam steps), for QVIRLLoss (each with its own N_E), AVRILLoss and BCLoss."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.modules.baselines import make_avril_networks, make_bc_network
from torchrl_qvirl.objectives import AVRILLoss, add_next_action
from torchrl_qvirl.trainers.ensemble import VmappedLoss, functional_loss

OBS, ACT, K = 3, 2, 3
NUM_EXPERT = (30, 45, 70)  # a different dataset size per member
TOL = dict(atol=1e-5, rtol=1e-5)


def demos(n, seed):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=gen)
    traj = torch.arange(n) // 10
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[9::10] = True
    td = TensorDict(
        observation=obs,
        action=(obs[:, 0] + 0.3 * torch.randn(n, generator=gen) > 0).long(),
        next=TensorDict(observation=obs + 0.1 * torch.randn(n, OBS, generator=gen), terminated=terminated,
                        batch_size=[n]),
        traj_id=traj,
        batch_size=[n],
    )
    return add_next_action(td)


def make_losses(method):
    losses = []
    for k, n in enumerate(NUM_EXPERT):
        torch.manual_seed(100 + k)
        if method == "qvirl":
            losses.append(QVIRLLoss(QVIRLEncoder.mlp(OBS, ACT, num_cells=(16,)), num_expert=n))
        elif method == "avril":
            losses.append(AVRILLoss(*make_avril_networks(OBS, ACT, num_cells=(16,))))
        else:
            losses.append(BCLoss(make_bc_network(OBS, ACT, num_cells=(16,)), loss_function="cross_entropy"))
    return losses


def batches(method, steps):
    replays = [QVIRLReplay(demos(n, seed=k), batch_size=16, seed=k) for k, n in enumerate(NUM_EXPERT)]
    out = []
    for _ in range(steps):
        b = torch.stack([r.sample() for r in replays])
        out.append(b if method == "qvirl" else b.get("expert"))
    return out


def total(out):
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def assert_params_equal(vloss, separate):
    for k, loss in enumerate(separate):
        mine = TensorDict.from_module(loss)
        stacked = vloss.params[k]
        assert set(mine.keys(True, True)) == set(stacked.keys(True, True))
        for key in mine.keys(True, True):
            torch.testing.assert_close(stacked.get(key).detach(), mine.get(key).detach(), **TOL, msg=f"member {k} {key}")


@pytest.mark.parametrize("method", ["qvirl", "avril", "bc"])
def test_vmapped_matches_separate_losses(method):
    losses = make_losses(method)
    separate = [copy.deepcopy(loss) for loss in losses]
    vloss = VmappedLoss(losses)
    assert vloss.num_members == K
    assert_params_equal(vloss, separate)
    data = batches(method, steps=6)

    # same per-member outputs
    out = vloss(data[0])
    assert out.batch_size == (K,)
    for k, loss in enumerate(separate):
        ref = loss(data[0][k])
        assert set(ref.keys()) == set(out.keys())
        for key in ref.keys():
            torch.testing.assert_close(out[key][k], ref[key], **TOL, msg=f"member {k} {key}")
    if method == "qvirl":  # the members really use their own N_E
        assert [loss.num_expert for loss in separate] == list(NUM_EXPERT)
        kl = out["loss_kl"].detach()
        swapped = copy.deepcopy(separate[0])
        swapped.set_dataset_sizes(num_expert=NUM_EXPERT[2])
        assert not torch.isclose(swapped(data[0][0])["loss_kl"], kl[0])

    # same parameters after a few Adam steps on the stacked batches
    vopt = torch.optim.Adam(vloss.params.values(True, True), lr=1e-2, weight_decay=1e-3)
    opts = [torch.optim.Adam(loss.parameters(), lr=1e-2, weight_decay=1e-3) for loss in separate]
    for batch in data[1:]:
        vopt.zero_grad()
        total(vloss(batch)).sum().backward()
        vopt.step()
        for k, (loss, opt) in enumerate(zip(separate, opts)):
            opt.zero_grad()
            total(loss(batch[k])).backward()
            opt.step()
    assert_params_equal(vloss, separate)
    # training moved the parameters (the comparison above is not between initial values)
    init = VmappedLoss(make_losses(method)).params
    diffs = [float((a - b).detach().abs().max()) for a, b in zip(init.values(True, True), vloss.params.values(True, True))
             if a.is_floating_point()]
    assert max(diffs) > 1e-3

    # member(k) is member k
    final = vloss(data[-1])
    for k in range(K):
        member = vloss.member(k)
        assert type(member) is type(separate[k])
        ref = member(data[-1][k])
        for key in ref.keys():
            torch.testing.assert_close(ref[key], final[key][k], **TOL)
            torch.testing.assert_close(ref[key], separate[k](data[-1][k])[key], **TOL)
        if method == "qvirl":
            assert member.num_expert == NUM_EXPERT[k]
        # a standalone copy: its parameters are not the stacked ones
        for p in member.parameters():
            assert p.device.type != "meta"


def test_member_is_detached_copy():
    vloss = VmappedLoss(make_losses("bc"))
    member = vloss.member(1)
    before = [p.clone() for p in vloss.params.values(True, True)]
    with torch.no_grad():
        for p in member.parameters():
            p.add_(1.0)
    for a, b in zip(before, vloss.params.values(True, True)):
        assert torch.equal(a, b)


def test_functional_loss_swaps_parameters():
    losses = make_losses("bc")
    batch = batches("bc", 1)[0]
    f = functional_loss(losses[0])
    params = TensorDict.from_module(losses[1])
    torch.testing.assert_close(f(params, batch[0])["loss_bc"], losses[1](batch[0])["loss_bc"])
    assert not torch.isclose(f(params, batch[0])["loss_bc"], losses[0](batch[0])["loss_bc"])


def test_wrong_stacked_batch_size_raises():
    vloss = VmappedLoss(make_losses("qvirl"))
    batch = batches("qvirl", 1)[0]
    with pytest.raises(ValueError, match="stacked over the 3 members"):
        vloss(batch[:2])
    with pytest.raises(ValueError, match="stacked over the 3 members"):
        vloss(batch[0])  # an unstacked batch


def test_bad_member_lists():
    with pytest.raises(ValueError, match="at least one"):
        VmappedLoss([])
    with pytest.raises(ValueError, match="one type"):
        VmappedLoss(make_losses("bc")[:1] + make_losses("avril")[:1])


def test_template_has_no_trainable_parameters():
    vloss = VmappedLoss(make_losses("qvirl"))
    names = [n for n, _ in vloss.named_parameters()]
    assert names and all(n.startswith("params.") for n in names)
    assert all(p.shape[0] == K for p in vloss.parameters())
