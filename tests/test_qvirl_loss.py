"""QVIRLLoss (Eq. 4/10/15), in the style of TorchRL's loss tests: outputs, keys, gradients,
minibatch scaling, KL batches, known dynamics, input validation, training."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss, RBFKernel
from torchrl_qvirl.functional import gaussian_kl, gaussian_kl_full, tabular_reward_moments, transition_reward_covariance
from torchrl_qvirl.objectives.qvirl import KERNEL_NUGGET

OBS, ACT = 3, 3
DIAGNOSTICS = ("log_likelihood", "expert_accuracy", "q_scale_mean", "reward_loc_mean", "reward_scale_mean")
OUT_KEYS = ("loss_likelihood", "loss_kl", *DIAGNOSTICS)


def make_transitions(batch, seed, obs_dim=OBS, num_actions=ACT, terminated_frac=0.25, policy=None):
    """[batch] transitions: observation, action (long [B]), next observation, next terminated [B, 1]."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, obs_dim, generator=gen)
    if policy is None:
        action = torch.randint(num_actions, (batch,), generator=gen)
    else:
        action = policy(obs)
    next_obs = torch.randn(batch, obs_dim, generator=gen)
    terminated = (torch.rand(batch, 1, generator=gen) < terminated_frac)
    return TensorDict(
        observation=obs,
        action=action,
        next=TensorDict(observation=next_obs, terminated=terminated, batch_size=[batch]),
        batch_size=[batch],
    )


def make_input(expert, kl=None):
    data = {"expert": expert}
    if kl is not None:
        data["kl"] = kl
    return TensorDict(data, batch_size=[])


def make_encoder(seed=0, **kwargs):
    torch.manual_seed(seed)
    return QVIRLEncoder.mlp(OBS, ACT, num_cells=(16, 16), **kwargs)


# ------------------------------------------------------------------ independent reference
def _rbf(x1, x2, lengthscale):
    return torch.exp(-0.5 * ((x1 - x2) ** 2).sum(-1) / lengthscale**2)


def reference_terms(encoder, expert, kl_td=None, gamma=0.99, alpha=1.0, lengthscale=1.0, prior_loc=0.0, prior_scale=1.0):
    """Re-implementation of Eq. 9 (per expert row) and Eq. 15 + Gaussian KL (per KL row)."""
    kl_td = expert if kl_td is None else kl_td
    with torch.no_grad():
        out = encoder(expert.select("observation").clone())
        loc, scale, emb = out["q_loc"], out["q_scale"], out["q_embedding"]
        a = expert["action"]
        k = _rbf(emb.unsqueeze(-2), emb.unsqueeze(-3), lengthscale)  # [B, A, A]
        v = scale.unsqueeze(-1) ** 2 + scale.unsqueeze(-2) ** 2 - 2 * scale.unsqueeze(-1) * scale.unsqueeze(-2) * k
        z = -alpha * (loc.unsqueeze(-1) - loc.unsqueeze(-2)) / torch.sqrt(1 + 3 / math.pi**2 * alpha**2 * v)
        log_p_all = -torch.log(torch.exp(z).sum(-1))
        log_p = log_p_all[torch.arange(a.shape[0]), a]

        cur = encoder(kl_td.select("observation").clone())
        nxt = encoder(kl_td["next"].select("observation").clone())
        rows = torch.arange(kl_td.shape[0])
        ka = kl_td["action"]
        na = nxt["q_loc"].argmax(-1)
        q_loc, q_scale, e = cur["q_loc"][rows, ka], cur["q_scale"][rows, ka], cur["q_embedding"][rows, ka]
        n_loc, n_scale, n_e = nxt["q_loc"][rows, na], nxt["q_scale"][rows, na], nxt["q_embedding"][rows, na]
        c = gamma * (1.0 - kl_td["next", "terminated"].reshape(-1).float())
        cross = _rbf(e, n_e, lengthscale)
        r_loc = q_loc - c * n_loc
        r_var = q_scale**2 - 2 * c * q_scale * n_scale * cross + c**2 * n_scale**2
        kl = (
            math.log(prior_scale) - 0.5 * torch.log(r_var)
            + (r_var + (r_loc - prior_loc) ** 2) / (2 * prior_scale**2) - 0.5
        )
    return log_p, kl, loc


# ------------------------------------------------------------------ outputs
def test_output_entries_and_detached_diagnostics():
    encoder = make_encoder()
    loss = QVIRLLoss(encoder)
    out = loss(make_input(make_transitions(16, 0)))
    assert set(out.keys()) == set(OUT_KEYS)
    assert set(loss.out_keys) == set(OUT_KEYS)
    assert out.batch_size == torch.Size([])
    for key in ("loss_likelihood", "loss_kl"):
        assert out[key].shape == ()
        assert out[key].requires_grad and out[key].grad_fn is not None
    for key in DIAGNOSTICS:
        assert out[key].shape == ()
        assert out[key].grad_fn is None and not out[key].requires_grad
        assert torch.isfinite(out[key])
    assert 0.0 <= out["expert_accuracy"].item() <= 1.0
    torch.testing.assert_close(out["log_likelihood"], -out["loss_likelihood"].detach())


def test_loss_matches_independent_reference():
    encoder = make_encoder()
    expert, kl = make_transitions(12, 1), make_transitions(20, 2)
    loss = QVIRLLoss(encoder, gamma=0.9, alpha=2.0, prior_loc=0.5, prior_scale=3.0)
    out = loss(make_input(expert, kl))
    log_p, kl_terms, loc = reference_terms(encoder, expert, kl, gamma=0.9, alpha=2.0, prior_loc=0.5, prior_scale=3.0)
    torch.testing.assert_close(out["loss_likelihood"].detach(), -log_p.mean(), rtol=1e-5, atol=1e-6)
    # N_KL = B_KL = 20, N_E = B_E = 12: loss_kl = Σ KL / N_E
    torch.testing.assert_close(out["loss_kl"].detach(), kl_terms.sum() / 12, rtol=1e-5, atol=1e-6)
    acc = (loc.argmax(-1) == expert["action"]).float().mean()
    torch.testing.assert_close(out["expert_accuracy"], acc)


def test_one_encoder_call_per_forward_matches_the_reference():
    """The expert rows, the KL rows and their next states go through the network in one grouped call
    (the classic-control step's speed), with the values of the per-group reference above."""
    encoder = make_encoder()
    calls = []
    encoder.module.register_forward_hook(lambda module, args, output: calls.append(args[0].shape[0]))
    expert, kl = make_transitions(12, 1), make_transitions(20, 2)
    loss = QVIRLLoss(encoder, gamma=0.9)
    out = loss(make_input(expert, kl))
    assert calls == [12 + 20 + 20]
    log_p, kl_terms, _ = reference_terms(encoder, expert, kl, gamma=0.9)
    torch.testing.assert_close(out["loss_likelihood"].detach(), -log_p.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_kl"].detach(), kl_terms.sum() / 12, rtol=1e-5, atol=1e-6)
    calls.clear()
    loss(expert)  # strictly batch: the KL rows are the expert rows, scored once
    assert calls == [12 + 12]


def test_action_formats_agree():
    """Categorical [B], categorical [B, 1] and one-hot [B, A] actions give the same loss."""
    encoder = make_encoder()
    expert = make_transitions(10, 3)
    loss = QVIRLLoss(encoder)
    ref = loss(make_input(expert))
    as_col = expert.clone()
    as_col["action"] = expert["action"].unsqueeze(-1)
    one_hot = expert.clone()
    one_hot["action"] = torch.nn.functional.one_hot(expert["action"], ACT)
    for variant in (as_col, one_hot):
        out = loss(make_input(variant))
        torch.testing.assert_close(out["loss_likelihood"], ref["loss_likelihood"])
        torch.testing.assert_close(out["loss_kl"], ref["loss_kl"])
    explicit = QVIRLLoss(encoder, action_space="one_hot")(make_input(one_hot))
    torch.testing.assert_close(explicit["loss_likelihood"], ref["loss_likelihood"])


def test_bool_one_hot_actions():
    """TorchRL's ``OneHot`` spec defaults to ``dtype=torch.bool``: such actions must be accepted
    (in the expert batch and in the KL batch) like integer one-hot actions."""
    encoder = make_encoder()
    expert, kl = make_transitions(10, 3), make_transitions(8, 35)
    ref = QVIRLLoss(encoder)(make_input(expert, kl))
    for td in (expert, kl):
        td["action"] = torch.nn.functional.one_hot(td["action"], ACT).bool()
    out = QVIRLLoss(encoder)(make_input(expert, kl))
    torch.testing.assert_close(out["loss_likelihood"], ref["loss_likelihood"])
    torch.testing.assert_close(out["loss_kl"], ref["loss_kl"])


def test_flat_expert_tensordict():
    """A TensorDict without an ``"expert"`` entry is itself the expert batch."""
    encoder = make_encoder()
    expert = make_transitions(10, 4)
    loss = QVIRLLoss(encoder)
    nested, flat = loss(make_input(expert)), loss(expert)
    for key in ("loss_likelihood", "loss_kl"):
        torch.testing.assert_close(nested[key], flat[key])


def test_deterministic():
    encoder = make_encoder()
    data = make_input(make_transitions(16, 5), make_transitions(16, 6))
    loss = QVIRLLoss(encoder, kl="full")
    a, b = loss(data.clone()), loss(data.clone())
    for key in OUT_KEYS:
        assert torch.equal(a[key], b[key]), key


# ------------------------------------------------------------------ keys
def _renamed(td):
    """Default layout -> renamed layout (expert -> demo, kl -> aux, action -> act, terminated -> term)."""
    out = {}
    for src, dst in (("expert", "demo"), ("kl", "aux")):
        sub = td[src]
        new = TensorDict(
            obs=sub["observation"],
            act=sub["action"],
            next=TensorDict(obs=sub["next", "observation"], term=sub["next", "terminated"], batch_size=sub.batch_size),
            batch_size=sub.batch_size,
        )
        out[dst] = new
    return TensorDict(out, batch_size=[])


def test_set_keys_reads_renamed_entries():
    encoder = make_encoder()
    renamed_encoder = QVIRLEncoder(
        encoder.module, in_keys=["obs"], out_keys=["mu", "sigma", "emb"], num_actions=ACT
    )
    data = make_input(make_transitions(12, 7), make_transitions(16, 8))
    ref = QVIRLLoss(encoder, gamma=0.95)(data)

    loss = QVIRLLoss(renamed_encoder, gamma=0.95)
    loss.set_keys(
        expert="demo", kl="aux", action="act", terminated="term", q_loc="mu", q_scale="sigma", q_embedding="emb"
    )
    assert loss.tensor_keys.action == "act" and loss.tensor_keys.expert == "demo"
    assert ("demo", "act") in loss.in_keys and ("demo", "next", "term") in loss.in_keys
    assert ("demo", "obs") in loss.in_keys
    out = loss(_renamed(data))
    for key in OUT_KEYS:
        torch.testing.assert_close(out[key], ref[key])
    # the renamed KL batch is read: dropping it changes the KL term
    no_kl = _renamed(data).exclude("aux")
    assert not torch.allclose(loss(no_kl)["loss_kl"], ref["loss_kl"])


@pytest.mark.parametrize(
    "rename, missing",
    [
        ({"action": "act"}, "act"),
        ({"terminated": "term"}, "term"),
        ({"q_loc": "mu"}, "mu"),
        ({"expert": "demo"}, "demo"),
    ],
)
def test_set_keys_old_layout_errors_clearly(rename, missing):
    """After renaming a key, the default layout must fail with an error naming the missing key
    (not an AttributeError on ``None``)."""
    loss = QVIRLLoss(make_encoder())
    loss.set_keys(**rename)
    with pytest.raises((KeyError, ValueError), match=missing):
        loss(make_input(make_transitions(8, 9)))


def test_set_keys_rejects_unknown_key():
    loss = QVIRLLoss(make_encoder())
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_missing_next_errors_clearly():
    expert = make_transitions(8, 10).exclude("next")
    with pytest.raises((KeyError, ValueError), match="next"):
        QVIRLLoss(make_encoder())(make_input(expert))


# ------------------------------------------------------------------ gradients
def _assert_all_grads_nonzero(loss, encoder):
    params = dict(loss.named_parameters())
    assert params, "the loss has no parameters"
    encoder_params = {id(p) for p in encoder.parameters()}
    assert encoder_params <= {id(p) for p in params.values()}, "the loss does not train the encoder's parameters"
    for name, p in params.items():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"


def test_gradients_reach_every_mlp_parameter():
    encoder = make_encoder()
    loss = QVIRLLoss(encoder)
    out = loss(make_input(make_transitions(16, 11), make_transitions(16, 12)))
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    _assert_all_grads_nonzero(loss, encoder)
    # each term on its own also trains the embeddings (through the kernel)
    for term in ("loss_likelihood", "loss_kl"):
        loss.zero_grad()
        loss(make_input(make_transitions(16, 11), make_transitions(16, 12)))[term].backward()
        _assert_all_grads_nonzero(loss, encoder)


def test_gradients_reach_every_tabular_parameter_and_learnable_kernel():
    num_states = 5
    encoder = QVIRLEncoder.tabular(num_states, ACT, generator=torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(1)
    s = torch.randint(num_states, (12,), generator=gen)
    s2 = torch.randint(num_states, (12,), generator=gen)
    eye = torch.eye(num_states)
    expert = TensorDict(
        observation=eye[s],
        action=torch.randint(ACT, (12,), generator=gen),
        next=TensorDict(observation=eye[s2], terminated=torch.zeros(12, 1, dtype=torch.bool), batch_size=[12]),
        batch_size=[12],
    )
    kernel = RBFKernel(lengthscale=1.5, learnable=True)
    loss = QVIRLLoss(encoder, kernel=kernel)
    out = loss(make_input(expert))
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    _assert_all_grads_nonzero(loss, encoder)
    assert kernel.log_lengthscale.grad is not None and kernel.log_lengthscale.grad != 0


# ------------------------------------------------------------------ minibatch scaling
def test_minibatch_scaling_is_exact():
    encoder = make_encoder()
    data = make_input(make_transitions(8, 13), make_transitions(10, 14))
    base = QVIRLLoss(encoder)(data)  # N_E = 8, N_KL = 10
    scaled = QVIRLLoss(encoder, num_expert=200, num_kl=3000)(data)
    torch.testing.assert_close(scaled["loss_likelihood"], base["loss_likelihood"])
    ratio = (3000 / 10) / (200 / 8)
    torch.testing.assert_close(scaled["loss_kl"], base["loss_kl"] * ratio, rtol=1e-6, atol=0)
    only_kl = QVIRLLoss(encoder, num_kl=30)(data)
    torch.testing.assert_close(only_kl["loss_kl"], base["loss_kl"] * 3, rtol=1e-6, atol=0)


def test_whole_dataset_as_batch():
    """num_expert=None (the batch is the whole set) equals num_expert=N with a full batch."""
    encoder = make_encoder()
    expert = make_transitions(24, 15)
    a = QVIRLLoss(encoder)(make_input(expert))
    b = QVIRLLoss(encoder, num_expert=24)(make_input(expert))
    for key in OUT_KEYS:
        torch.testing.assert_close(a[key], b[key])
    # and with the KL over the expert batch, loss_kl = mean KL, whatever N_E
    c = QVIRLLoss(encoder, num_expert=1000)(make_input(expert))
    torch.testing.assert_close(c["loss_kl"], a["loss_kl"])
    _, kl_terms, _ = reference_terms(encoder, expert)
    torch.testing.assert_close(a["loss_kl"].detach(), kl_terms.mean(), rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ the "kl" batch
def test_kl_batch_absent_or_empty_uses_expert_batch():
    encoder = make_encoder()
    expert = make_transitions(10, 16)
    loss = QVIRLLoss(encoder, num_kl=999)
    absent = loss(make_input(expert))
    empty = loss(make_input(expert, make_transitions(10, 17)[:0]))
    as_kl = QVIRLLoss(encoder)(make_input(expert, expert.clone()))
    for out in (empty, as_kl):
        torch.testing.assert_close(out["loss_kl"], absent["loss_kl"])
        torch.testing.assert_close(out["loss_likelihood"], absent["loss_likelihood"])
    other = QVIRLLoss(encoder)(make_input(expert, make_transitions(10, 17)))
    assert not torch.allclose(other["loss_kl"], absent["loss_kl"])


def test_kl_weight_rows():
    """With kl_weight w_i: loss_kl = Σ_i w_i KL_i / N_E (num_kl is then irrelevant)."""
    encoder = make_encoder()
    expert, kl = make_transitions(6, 18), make_transitions(9, 19)
    w = torch.rand(9, generator=torch.Generator().manual_seed(0)) * 5
    kl_w = kl.clone()
    kl_w["kl_weight"] = w
    _, kl_terms, _ = reference_terms(encoder, expert, kl)
    for num_kl in (None, 12345):
        out = QVIRLLoss(encoder, num_expert=40, num_kl=num_kl)(make_input(expert, kl_w))
        torch.testing.assert_close(out["loss_kl"].detach(), (w * kl_terms).sum() / 40, rtol=1e-5, atol=1e-6)
    # a [B, 1] weight works too
    kl_w["kl_weight"] = w.unsqueeze(-1)
    out = QVIRLLoss(encoder, num_expert=40)(make_input(expert, kl_w))
    torch.testing.assert_close(out["loss_kl"].detach(), (w * kl_terms).sum() / 40, rtol=1e-5, atol=1e-6)
    # uniform weights N_KL / B_KL reproduce the unweighted estimate
    kl_w["kl_weight"] = torch.full((9,), 100 / 9)
    weighted = QVIRLLoss(encoder)(make_input(expert, kl_w))
    unweighted = QVIRLLoss(encoder, num_kl=100)(make_input(expert, kl))
    torch.testing.assert_close(weighted["loss_kl"], unweighted["loss_kl"], rtol=1e-5, atol=1e-6)


def test_prior_callables_receive_kl_points():
    encoder = make_encoder()
    expert, kl = make_transitions(6, 20), make_transitions(7, 21)
    seen = {}

    def prior_loc(points):
        seen["batch_size"] = points.batch_size
        seen["action"] = points["action"].clone()
        return points["observation"][:, 0]

    out = QVIRLLoss(encoder, prior_loc=prior_loc, prior_scale=lambda p: torch.full(p.batch_size, 2.0))(
        make_input(expert, kl)
    )
    assert seen["batch_size"] == torch.Size([7])
    assert torch.equal(seen["action"], kl["action"])
    _, ref, _ = reference_terms(encoder, expert, kl, prior_loc=kl["observation"][:, 0], prior_scale=2.0)
    torch.testing.assert_close(out["loss_kl"].detach(), ref.sum() / 6, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ kl="full"
def test_full_kl_matches_meanfield_without_correlations():
    """With a tiny lengthscale every off-diagonal kernel value is 0 (distinct embeddings), so the
    reward covariance is diagonal and the joint KL is the sum of the mean-field KLs (up to the
    1e-6 relative Cholesky jitter)."""
    encoder = make_encoder()
    data = make_input(make_transitions(8, 22), make_transitions(12, 23))
    kernel = RBFKernel(lengthscale=1e-3)
    mf = QVIRLLoss(encoder, kernel=kernel, num_kl=50)(data)
    full = QVIRLLoss(encoder, kernel=kernel, kl="full", num_kl=50)(data)
    torch.testing.assert_close(full["loss_kl"], mf["loss_kl"], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(full["loss_likelihood"], mf["loss_likelihood"])


def test_full_kl_with_correlations_matches_manual():
    encoder = make_encoder()
    expert, kl_td = make_transitions(8, 24), make_transitions(6, 25, terminated_frac=0.5)
    gamma = 0.9
    full = QVIRLLoss(encoder, kl="full", gamma=gamma, prior_scale=2.0)(make_input(expert, kl_td))
    mf = QVIRLLoss(encoder, gamma=gamma, prior_scale=2.0)(make_input(expert, kl_td))
    with torch.no_grad():
        cur = encoder(kl_td.select("observation").clone())
        nxt = encoder(kl_td["next"].select("observation").clone())
        rows = torch.arange(6)
        a, na = kl_td["action"], nxt["q_loc"].argmax(-1)
        emb = torch.cat([cur["q_embedding"][rows, a], nxt["q_embedding"][rows, na]])
        corr = _rbf(emb.unsqueeze(-2), emb.unsqueeze(-3), 1.0)
        corr = (1 - KERNEL_NUGGET) * corr + KERNEL_NUGGET * torch.eye(12)
        term = kl_td["next", "terminated"].reshape(-1)
        cov = transition_reward_covariance(cur["q_scale"][rows, a], nxt["q_scale"][rows, na], corr, gamma, term)
        r_loc = cur["q_loc"][rows, a] - gamma * (~term).float() * nxt["q_loc"][rows, na]
        ref = gaussian_kl_full(r_loc, cov, 0.0, 4.0 * torch.eye(6))
    torch.testing.assert_close(full["loss_kl"].detach(), ref / 8, rtol=1e-5, atol=1e-6)
    # the correlations matter here: the joint KL differs from the mean-field one
    assert not torch.allclose(full["loss_kl"], mf["loss_kl"], rtol=1e-3)
    # a prior covariance callable equal to the default reproduces it
    custom = QVIRLLoss(encoder, kl="full", gamma=gamma, prior_covariance=lambda p: 4.0 * torch.eye(p.shape[0]))(
        make_input(expert, kl_td)
    )
    torch.testing.assert_close(custom["loss_kl"], full["loss_kl"])


def test_full_kl_with_uniform_kl_weight():
    """Full KL with weights: scaled by the mean weight, so uniform w = N_KL / B_KL matches num_kl."""
    encoder = make_encoder()
    expert, kl_td = make_transitions(8, 36), make_transitions(6, 37)
    weighted = kl_td.clone()
    weighted["kl_weight"] = torch.full((6,), 50 / 6)
    a = QVIRLLoss(encoder, kl="full")(make_input(expert, weighted))
    b = QVIRLLoss(encoder, kl="full", num_kl=50)(make_input(expert, kl_td))
    torch.testing.assert_close(a["loss_kl"], b["loss_kl"], rtol=1e-5, atol=1e-6)


def test_full_kl_gradients():
    encoder = make_encoder()
    loss = QVIRLLoss(encoder, kl="full")
    out = loss(make_input(make_transitions(8, 26), make_transitions(8, 27)))
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    _assert_all_grads_nonzero(loss, encoder)


# ------------------------------------------------------------------ known dynamics
@pytest.fixture
def tabular_mdp():
    gen = torch.Generator().manual_seed(5)
    num_states, num_actions = 4, 3
    transition = torch.rand(num_states, num_actions, num_states, generator=gen) ** 2
    transition = transition / transition.sum(-1, keepdim=True)
    terminal = torch.tensor([False, False, False, True])
    encoder = QVIRLEncoder.tabular(num_states, num_actions, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():  # move away from the symmetric initialisation
        encoder.module.loc.copy_(torch.randn(num_states, num_actions, generator=gen))
        encoder.module.log_scale.copy_(0.3 * torch.randn(num_states, num_actions, generator=gen))
    states = torch.tensor([0, 1, 1, 2, 0])
    expert = TensorDict(
        observation=torch.eye(num_states)[states],
        action=torch.tensor([1, 0, 2, 2, 1]),
        batch_size=[5],
    )
    return dict(transition=transition, terminal=terminal, encoder=encoder, expert=expert)


@pytest.mark.parametrize("kl_mode", ["meanfield", "full"])
def test_known_dynamics_kl_over_all_state_actions(tabular_mdp, kl_mode):
    m = tabular_mdp
    num_states = m["transition"].shape[0]
    gamma = 0.9
    loss = QVIRLLoss(
        m["encoder"], gamma=gamma, kl=kl_mode, prior_scale=1.5,
        transition=m["transition"], terminal=m["terminal"], state_observations=torch.eye(num_states),
    )
    out = loss(make_input(m["expert"]))  # no ("next", ...) entries needed
    with torch.no_grad():
        loc, scale, emb = m["encoder"].module.table()
        flat = emb.reshape(-1, emb.shape[-1])
        corr = _rbf(flat.unsqueeze(-2), flat.unsqueeze(-3), 1.0)
        corr = (1 - KERNEL_NUGGET) * corr + KERNEL_NUGGET * torch.eye(flat.shape[0])
        r_loc, r_scale, r_cov = tabular_reward_moments(
            loc, scale, corr, m["transition"], gamma, m["terminal"], return_cov=True
        )
        if kl_mode == "meanfield":
            ref = gaussian_kl(r_loc, r_scale, 0.0, 1.5).sum()
        else:
            ref = gaussian_kl_full(r_loc.reshape(-1), r_cov, 0.0, 2.25 * torch.eye(flat.shape[0]))
    torch.testing.assert_close(out["loss_kl"].detach(), ref / 5, rtol=1e-5, atol=1e-6)
    # the KL entry is ignored with known dynamics
    other = make_transitions(7, 28, obs_dim=num_states)
    with_kl = loss(make_input(m["expert"], other))
    torch.testing.assert_close(with_kl["loss_kl"], out["loss_kl"])
    # the tabular rewards are exposed
    points, t_loc, t_scale, _ = loss.tabular_rewards()
    assert points.batch_size == torch.Size([num_states * 3])
    assert torch.equal(points["action"], torch.arange(3).repeat(num_states))
    torch.testing.assert_close(t_loc, r_loc)


def test_known_dynamics_integer_states_and_gradients(tabular_mdp):
    m = tabular_mdp
    loss = QVIRLLoss(
        m["encoder"], transition=m["transition"], terminal=m["terminal"], state_observations=torch.arange(4)
    )
    expert = m["expert"].clone()
    expert["observation"] = expert["observation"].argmax(-1)
    onehot = QVIRLLoss(
        m["encoder"], transition=m["transition"], terminal=m["terminal"], state_observations=torch.eye(4)
    )(make_input(m["expert"]))
    out = loss(make_input(expert))
    torch.testing.assert_close(out["loss_kl"], onehot["loss_kl"])
    torch.testing.assert_close(out["loss_likelihood"], onehot["loss_likelihood"])
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    _assert_all_grads_nonzero(loss, m["encoder"])
    # every state's Q-values get a KL gradient, also unvisited state 3 (terminal)
    assert (m["encoder"].module.loc.grad[3] != 0).all()


# ------------------------------------------------------------------ validation
def test_invalid_constructor_arguments(tabular_mdp):
    encoder = make_encoder()
    continuous = QVIRLEncoder.mlp(OBS, None, action_dim=2)
    with pytest.raises(ValueError, match="continuous"):
        QVIRLLoss(continuous)
    for gamma in (1.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="gamma"):
            QVIRLLoss(encoder, gamma=gamma)
    with pytest.raises(ValueError, match="alpha"):
        QVIRLLoss(encoder, alpha=0.0)
    with pytest.raises(ValueError, match="prior_covariance"):
        QVIRLLoss(encoder, prior_covariance=lambda p: torch.eye(p.shape[0]))
    with pytest.raises(ValueError, match="kl"):
        QVIRLLoss(encoder, kl="diag")
    with pytest.raises(ValueError, match="prior_scale"):
        QVIRLLoss(encoder, prior_scale=-1.0)
    with pytest.raises(ValueError, match="num_expert"):
        QVIRLLoss(encoder, num_expert=0)
    with pytest.raises(ValueError, match="action_space"):
        QVIRLLoss(encoder, action_space="continuous")
    with pytest.raises(ValueError, match="known dynamics"):
        QVIRLLoss(encoder, transition=tabular_mdp["transition"])
    with pytest.raises(ValueError, match="terminal"):
        QVIRLLoss(
            encoder, transition=tabular_mdp["transition"], terminal=torch.zeros(3, dtype=torch.bool),
            state_observations=torch.eye(4),
        )


def test_invalid_batches():
    loss = QVIRLLoss(make_encoder())
    with pytest.raises(ValueError, match="empty"):
        loss(make_input(make_transitions(4, 29)[:0]))
    wrong_shape = make_transitions(6, 30)
    wrong_shape["action"] = torch.zeros(6, 2, dtype=torch.long)
    with pytest.raises(ValueError, match="action"):
        loss(make_input(wrong_shape))
    float_action = make_transitions(6, 31)
    float_action["action"] = float_action["action"].float()
    with pytest.raises(ValueError, match="integer"):
        loss(make_input(float_action))
    bad_one_hot = make_transitions(6, 32)
    bad_one_hot["action"] = torch.zeros(6, ACT + 1)
    with pytest.raises(ValueError, match="one-hot"):
        QVIRLLoss(make_encoder(), action_space="one_hot")(make_input(bad_one_hot))
    two_dims = make_transitions(6, 33).reshape(2, 3)
    with pytest.raises(ValueError, match="one batch dim"):
        loss(make_input(two_dims))


# ------------------------------------------------------------------ training
def test_adam_steps_fit_the_expert():
    """A few Adam steps on a fixed batch lower the loss and raise the expert accuracy."""
    w = torch.tensor([[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 1.0]])
    expert = make_transitions(64, 34, policy=lambda obs: (obs @ w).argmax(-1), terminated_frac=0.0)
    encoder = make_encoder(seed=1)
    loss = QVIRLLoss(encoder, num_expert=64)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    data = make_input(expert)
    first = loss(data)
    start_loss = (first["loss_likelihood"] + first["loss_kl"]).item()
    start_acc = first["expert_accuracy"].item()
    for _ in range(60):
        out = loss(data)
        optim.zero_grad()
        (out["loss_likelihood"] + out["loss_kl"]).backward()
        optim.step()
    final = loss(data)
    assert (final["loss_likelihood"] + final["loss_kl"]).item() < start_loss - 0.1
    assert final["expert_accuracy"].item() > max(start_acc, 0.8)
