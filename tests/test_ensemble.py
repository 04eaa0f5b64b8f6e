"""VmappedLoss: K members trained in one vmapped step match K separately trained losses (outputs,
parameters after Adam steps), for QVIRLLoss (each with its own N_E), AVRILLoss and BCLoss; with
continuous actions (random contrast actions) each member draws its own, and its outputs are equal in
distribution to a separate call's."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import BCLoss

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.modules.baselines import make_avril_networks, make_bc_network, make_continuous_avril_networks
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


def _step_together(vloss, separate, batches, make_optimizer):
    """The same optimiser steps on the vmapped members and on the separate losses (member k sees batch[k])."""
    vopt = make_optimizer(vloss.params.values(True, True))
    opts = [make_optimizer(loss.parameters()) for loss in separate]
    for batch in batches:
        vopt.zero_grad()
        total(vloss(batch)).sum().backward()
        vopt.step()
        for k, (loss, opt) in enumerate(zip(separate, opts)):
            opt.zero_grad()
            total(loss(batch[k])).backward()
            opt.step()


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
    _step_together(vloss, separate, data[1:], lambda params: torch.optim.Adam(params, lr=1e-2, weight_decay=1e-3))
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


@pytest.mark.parametrize("method", ["qvirl", "avril", "bc"])
def test_discrete_losses_ignore_randomness(method):
    """The discrete losses make no random draws: randomness="different" (the default) gives the
    very numbers of randomness="error" (which would raise on any draw) and leaves the RNG alone."""
    batch = batches(method, 1)[0]
    default, strict = VmappedLoss(make_losses(method)), VmappedLoss(make_losses(method), randomness="error")
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    out = default(batch)
    assert torch.equal(torch.random.get_rng_state(), before)
    ref = strict(batch)
    for key in out.keys():
        assert torch.equal(out[key], ref[key]), key


def test_bad_randomness_raises():
    with pytest.raises(ValueError, match="randomness"):
        VmappedLoss(make_losses("bc"), randomness="per-member")


# ---------------------------------------------------------------------- continuous actions
CSPEC = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(ACT,))
# a zero-width box: the uniform draws are all `low`, so the outputs do not depend on the RNG
POINT = Bounded(low=torch.tensor([0.5, -1.0]), high=torch.tensor([0.5, -1.0]), shape=(ACT,))
CONTINUOUS = ("qvirl", "qvirl_kl_contrast", "avril")
# outputs that depend on the uniform draws (on a batch with non-terminal transitions)
RANDOM_KEYS = {"qvirl": ("loss_likelihood", "loss_kl"), "qvirl_kl_contrast": ("loss_likelihood", "loss_kl"),
               "avril": ("loss_likelihood", "loss_td")}


def continuous_demos(n, seed, terminated_every=10):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=gen)
    low, high = CSPEC.space.low, CSPEC.space.high
    action = (low + (high - low) * torch.sigmoid(obs[:, :ACT] + 0.3 * torch.randn(n, ACT, generator=gen)))
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[terminated_every - 1::terminated_every] = True
    td = TensorDict(
        observation=obs,
        action=action,
        next=TensorDict(observation=obs + 0.1 * torch.randn(n, OBS, generator=gen), terminated=terminated,
                        batch_size=[n]),
        traj_id=torch.arange(n) // terminated_every,
        batch_size=[n],
    )
    return add_next_action(td)


def make_continuous_loss(method, spec=CSPEC, num_expert=40, seed=0):
    torch.manual_seed(seed)
    if method.startswith("qvirl"):
        extra = dict(kl_contrast_actions=3) if method == "qvirl_kl_contrast" else {}
        return QVIRLLoss(QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(16,)), num_expert=num_expert,
                         contrast=ContrastActions(action_spec=spec, num_contrast_actions=8, **extra))
    # next_action="max": "demonstrated" branches on the data (see test_data_dependent_branch_names_the_loss)
    return AVRILLoss(*make_continuous_avril_networks(OBS, ACT, num_cells=(16,)),
                     contrast=ContrastActions(action_spec=spec, num_contrast_actions=8), next_action="max")


def continuous_batches(method, steps, n=40, terminated_every=10):
    replays = [QVIRLReplay(continuous_demos(n, seed=k, terminated_every=terminated_every), batch_size=16, seed=k)
               for k in range(K)]
    out = []
    for _ in range(steps):
        b = torch.stack([r.sample() for r in replays])
        out.append(b if method.startswith("qvirl") else b.get("expert"))
    return out


@pytest.mark.parametrize("method", CONTINUOUS)
def test_continuous_members_train(method):
    """(a) Continuous losses (uniform contrast actions) run under VmappedLoss and train: finite
    outputs, and every member's loss on its fixed batch falls over a few Adam steps."""
    vloss = VmappedLoss([make_continuous_loss(method, seed=10 + k) for k in range(K)])
    batch = continuous_batches(method, 1)[0]
    opt = torch.optim.Adam(vloss.params.values(True, True), lr=1e-2)
    torch.manual_seed(0)
    history = []
    for _ in range(40):
        out = vloss(batch)
        assert out.batch_size == (K,)
        assert all(torch.isfinite(v).all() for v in out.values())
        loss = total(out)
        history.append(loss.detach())
        opt.zero_grad()
        loss.sum().backward()
        opt.step()
    history = torch.stack(history)  # [steps, K]
    assert (history[-5:].mean(0) < history[:5].mean(0)).all(), history


@pytest.mark.parametrize("method", CONTINUOUS)
def test_continuous_members_draw_their_own_actions(method):
    """(b) Identical members on identical batches differ through their own draws under
    randomness="different", and agree exactly under randomness="same" (one shared draw)."""
    loss = make_continuous_loss(method)
    batch = torch.stack([continuous_batches(method, 1)[0][0]] * K)
    torch.manual_seed(0)
    out = VmappedLoss([copy.deepcopy(loss) for _ in range(K)])(batch)
    for key in RANDOM_KEYS[method]:
        values = out[key].detach()
        assert len(set(values.tolist())) == K, (key, values)  # pairwise different
    torch.manual_seed(0)
    same = VmappedLoss([copy.deepcopy(loss) for _ in range(K)], randomness="same")(batch)
    for key in same.keys():
        assert torch.equal(same[key], same[key][:1].expand(K)), key
    with pytest.raises(RuntimeError, match="random"):
        VmappedLoss([copy.deepcopy(loss) for _ in range(K)], randomness="error")(batch)


Z = 4.5  # two-sided normal tail 7e-6 per check


@pytest.mark.parametrize("method", CONTINUOUS)
def test_continuous_members_equal_in_distribution_to_separate_calls(method):
    """(c) With identical parameters and batch, the K×R vmapped values of each random output have
    the mean and spread of K×R separate (non-vmapped) calls, and the members are uncorrelated.

    Tolerances (n = K·R values per side, all independent): the mean difference over its standard
    error sqrt(s_v²/n + s_s²/n) is below Z; for the spread, log(s_v²/s_s²) has standard error
    sqrt((κ_v − 1)/n + (κ_s − 1)/n) (delta method, κ the sample kurtosis, = 3 for a normal) and is
    below Z of them; for independence, the correlation of two members' values over the R repeats
    is ~N(0, 1/R), so |r| < Z/sqrt(R). With Z = 4.5 each check fails by chance with probability
    ~7e-6 (the test is seeded, so it is deterministic); the mean check resolves a shift of
    Z·sqrt(2/n) ≈ 0.26 standard deviations, the spread check a ratio of s_v/s_s off by ~±35%, and
    the correlation check rejects shared draws (r = 1, as randomness="same" gives)."""
    R = 200
    loss = make_continuous_loss(method)
    batch = continuous_batches(method, 1)[0][0]
    vloss = VmappedLoss([copy.deepcopy(loss) for _ in range(K)])
    stacked = torch.stack([batch] * K)
    torch.manual_seed(0)
    with torch.no_grad():
        vmapped = torch.stack([vloss(stacked).select(*RANDOM_KEYS[method]).to_tensordict() for _ in range(R)])  # [R, K]
        separate = torch.stack([loss(batch).select(*RANDOM_KEYS[method]).to_tensordict() for _ in range(R * K)])
    n = R * K
    for key in RANDOM_KEYS[method]:
        v, s = vmapped[key].double(), separate[key].double()
        assert s.std() > 0, f"{key} does not depend on the draws"
        flat = v.reshape(-1)
        z_mean = (flat.mean() - s.mean()) / (flat.var() / n + s.var() / n).sqrt()
        assert abs(z_mean) < Z, (key, float(z_mean))

        def kurtosis(x):
            c = x - x.mean()
            return c.pow(4).mean() / c.pow(2).mean().pow(2)

        se_log_var = ((kurtosis(flat) - 1) / n + (kurtosis(s) - 1) / n).sqrt()
        z_var = torch.log(flat.var() / s.var()) / se_log_var
        assert abs(z_var) < Z, (key, float(z_var))
        corr = torch.corrcoef(v.T)  # [K, K] over the R repeats
        off = corr[~torch.eye(K, dtype=torch.bool)]
        assert off.abs().max() < Z / R ** 0.5, (key, corr)


def assert_outputs_match(out, separate, batch):
    for k, loss in enumerate(separate):
        ref = loss(batch[k])
        assert set(ref.keys()) == set(out.keys())
        for key in ref.keys():
            torch.testing.assert_close(out[key][k], ref[key], **TOL, msg=f"member {k} {key}")


@pytest.mark.parametrize("method", CONTINUOUS)
def test_continuous_members_match_separate_losses_without_randomness(method):
    """(d) On a zero-width action box the uniform draws are constant (`low`), so every output is a
    deterministic function of (parameters, batch): K members with their own initialisation, N_E and
    batches match K separate losses exactly, before and after a few optimiser steps, and member(k)
    is member k. Same vmapped code path (the draws are still made, per member), minus their values.
    SGD, not Adam: Adam's normalised step (≈ lr·sign(g) early on) turns float-rounding differences
    in near-zero gradient entries (the two sides sum in different orders) into lr-sized parameter
    differences, which the constant candidates here make common."""
    losses = [make_continuous_loss(method, spec=POINT, num_expert=n, seed=20 + k) for k, n in enumerate(NUM_EXPERT)]
    separate = [copy.deepcopy(loss) for loss in losses]
    vloss = VmappedLoss(losses)
    data = continuous_batches(method, steps=5)
    assert_outputs_match(vloss(data[0]), separate, data[0])
    _step_together(vloss, separate, data[1:], lambda params: torch.optim.SGD(params, lr=0.05))
    assert_params_equal(vloss, separate)
    assert_outputs_match(vloss(data[-1]), separate, data[-1])
    for k in range(K):
        member = vloss.member(k)
        ref = member(data[-1][k])
        for key in ref.keys():
            torch.testing.assert_close(ref[key], separate[k](data[-1][k])[key], **TOL)


DETERMINISTIC_ON_TERMINAL = {"qvirl": ("loss_kl", "reward_loc_mean", "reward_scale_mean"),
                             "avril": ("loss_kl", "loss_td", "reward_loc_mean", "reward_scale_mean")}


@pytest.mark.parametrize("method", ["qvirl", "avril"])
def test_continuous_draw_free_outputs_match_separate_losses(method):
    """(d) On the real box, with every transition terminal, the reward moments, KL and TD terms
    involve only the taken action (no next-state candidates), so they match separate calls exactly
    while the likelihood (over the random contrast actions) only matches in distribution."""
    losses = [make_continuous_loss(method, num_expert=n, seed=30 + k) for k, n in enumerate(NUM_EXPERT)]
    separate = [copy.deepcopy(loss) for loss in losses]
    batch = continuous_batches(method, 1, terminated_every=1)[0]
    out = VmappedLoss(losses)(batch)
    for k, loss in enumerate(separate):
        ref = loss(batch[k])
        for key in DETERMINISTIC_ON_TERMINAL[method]:
            torch.testing.assert_close(out[key][k], ref[key], **TOL, msg=f"member {k} {key}")


def test_data_dependent_branch_names_the_loss():
    """A continuous AVRILLoss with next_action="demonstrated" (its default, as in the safety recipe)
    scores next-state candidates only on rows without a demonstrated next action (`if need.any()`,
    `need.nonzero()`): torch.vmap cannot batch that, and VmappedLoss says so. When AVRILLoss gets a
    branch-free path (torch.where over all rows) this test should become a training test."""
    losses = []
    for k in range(K):
        torch.manual_seed(k)
        losses.append(AVRILLoss(*make_continuous_avril_networks(OBS, ACT, num_cells=(16,)),
                                contrast=ContrastActions(action_spec=CSPEC, num_contrast_actions=8)))
    batch = continuous_batches("avril", 1)[0]
    with pytest.raises(RuntimeError, match="AVRILLoss branches on per-member tensor values"):
        VmappedLoss(losses)(batch)


def test_value_checks_raise_eagerly_and_leave_the_vmapped_step_alone():
    """The functional API's value checks (here: a fractional termination flag, read as True by ``.bool()``
    before) raise in an eager call of a member's loss; inside VmappedLoss they are skipped (torch.vmap
    cannot branch on a batched tensor's values), so K members still take vmapped Adam steps equal to
    the members' separate steps."""
    losses = make_losses("qvirl")
    separate = [copy.deepcopy(loss) for loss in losses]
    vloss = VmappedLoss(losses)
    data = batches("qvirl", steps=3)
    bad = data[0][0].clone()
    bad.set(("kl", "next", "terminated"), torch.full_like(bad["kl", "next", "terminated"], 0.5, dtype=torch.float32))
    with pytest.raises(ValueError, match="terminated must be bool or 0/1 flags; got values such as \\[0.5"):
        separate[0](bad)
    _step_together(vloss, separate, data, lambda params: torch.optim.Adam(params, lr=1e-2))
    assert_params_equal(vloss, separate)
    out = vloss(data[-1])
    assert all(torch.isfinite(v).all() for k, v in out.items() if k.startswith("loss_"))
