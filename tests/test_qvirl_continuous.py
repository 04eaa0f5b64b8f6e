"""QVIRLLoss with continuous actions (App. B.3): Eq. 9 over the expert action and sampled contrast
actions, the next-state argmax over sampled candidates, and the optional local contrasts."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.functional import meanfield_log_prob

from continuous_helpers import KnownPosterior, Opaque

OBS, ACT = 3, 2
SPEC = Bounded(low=torch.tensor([-1.0, -2.0]), high=torch.tensor([1.0, 0.0]), shape=(ACT,))


_Known = KnownPosterior


def known_encoder():
    return QVIRLEncoder(_Known(), in_keys=("observation", "action"), num_actions=None)


def batch(n=10, seed=0, terminated=False):
    gen = torch.Generator().manual_seed(seed)
    low, high = SPEC.space.low, SPEC.space.high
    return TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=low + (high - low) * torch.rand(n, ACT, generator=gen),
        next=TensorDict(observation=torch.randn(n, OBS, generator=gen),
                        terminated=torch.full((n, 1), terminated), batch_size=[n]),
        batch_size=[n],
    )


def test_continuous_likelihood_is_eq9_over_the_sampled_action_set():
    loss = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=15))
    data = batch()
    torch.manual_seed(0)
    out = loss(data)
    torch.manual_seed(0)
    low, high = SPEC.space.low, SPEC.space.high
    cand = torch.cat([data["action"].unsqueeze(1), low + (high - low) * torch.rand(10, 15, ACT)], 1)  # forward's first draw
    assert cand.shape == (10, 16, ACT)
    torch.testing.assert_close(cand[:, 0], data["action"])
    assert SPEC.is_in(cand.reshape(-1, ACT))
    mu, sigma, e = _Known()(data["observation"], cand)
    corr = torch.exp(-0.5 * (e.unsqueeze(-2) - e.unsqueeze(-3)).pow(2).sum(-1))
    manual = meanfield_log_prob(mu, sigma, corr)[:, 0].mean()
    torch.testing.assert_close(out["loss_likelihood"], -manual)
    torch.testing.assert_close(out["expert_accuracy"], (mu.argmax(-1) == 0).float().mean())


def test_terminated_transitions_reward_is_q_of_the_taken_action():
    loss = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=8))
    data = batch(terminated=True)
    out = loss(data)
    mu, sigma, _ = _Known()(data["observation"], data["action"])
    torch.testing.assert_close(out["reward_loc_mean"], mu.mean())
    torch.testing.assert_close(out["reward_scale_mean"], sigma.mean())


def test_next_state_argmax_uses_the_best_sampled_candidate():
    """Non-terminal: μ_R = μ(s, a) − γ μ(s', â') with â' the best of the uniform candidates, so
    μ_R ≥ μ(s, a) − γ·max_a μ(s', a) = μ(s, a) − γ·(−dist to box)² and → it as candidates grow."""
    data = batch(n=6)
    mu, _, _ = _Known()(data["observation"], data["action"])
    target = data["next", "observation"] @ _Known().weight.T
    best = target.clamp(SPEC.space.low, SPEC.space.high)
    max_next = -(best - target).pow(2).sum(-1)
    few = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=3), gamma=0.9)
    many = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4000), gamma=0.9)
    torch.manual_seed(1)
    r_few = few(data)["reward_loc_mean"]
    torch.manual_seed(1)
    r_many = many(data)["reward_loc_mean"]
    exact = (mu - 0.9 * max_next).mean()
    assert r_few >= exact - 1e-5 and r_many >= exact - 1e-5
    assert abs(r_many - exact) < abs(r_few - exact) + 1e-6
    assert abs(r_many - exact) < 0.02


def test_gradients_reach_the_mlp_and_outputs_are_finite():
    enc = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(16,))
    loss = QVIRLLoss(enc, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=12))
    out = loss(TensorDict(expert=batch(), kl=batch(seed=4), batch_size=[]))
    assert all(torch.isfinite(v) for v in out.values())
    (out["loss_likelihood"] + out["loss_kl"]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_contrast_action_kl_adds_eq10_at_sampled_actions_with_the_rows_next_state():
    """kl_contrast_actions=M: each KL row adds w/M Σ_m KL(N(μ_R, σ_R²) || N(0, 1)) with
    μ_R = μ(s, a_m) − γ μ(s', â'), σ_R² from Lemma 1 with k(e(s, a_m), e(s', â')), â' the row's
    greedy next action; the uniform draws come after the likelihood's and the next-state ones."""
    data, kl = batch(n=5), batch(n=7, seed=3)
    td = TensorDict(expert=data, kl=kl, batch_size=[])
    base = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=6), gamma=0.9)
    with_c = QVIRLLoss(known_encoder(), gamma=0.9, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=6,
                                                                            kl_contrast_actions=4, kl_contrast_weight=2.0))
    zero_w = QVIRLLoss(known_encoder(), gamma=0.9, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=6,
                                                                            kl_contrast_actions=4, kl_contrast_weight=0.0))
    outs = []
    for loss in (base, with_c, zero_w):
        torch.manual_seed(5)
        outs.append(loss(td))
    torch.testing.assert_close(outs[2]["loss_kl"], outs[0]["loss_kl"])
    torch.testing.assert_close(outs[1]["loss_likelihood"], outs[0]["loss_likelihood"])
    # manual: replay the draws (likelihood candidates, next-state candidates, KL contrast actions)
    torch.manual_seed(5)
    low, high = SPEC.space.low, SPEC.space.high
    torch.rand(5, 6, ACT)
    nxt = low + (high - low) * torch.rand(7, 6, ACT)
    acts = low + (high - low) * torch.rand(7, 4, ACT)
    known = _Known()
    n_mu, n_sig, n_e = known(kl["next", "observation"], nxt)
    best = n_mu.argmax(-1)
    rows = torch.arange(7)
    n_mu, n_sig, n_e = n_mu[rows, best], n_sig[rows, best], n_e[rows, best]
    c_mu, c_sig, c_e = known(kl["observation"], acts)
    k = torch.exp(-0.5 * (c_e - n_e[:, None]).pow(2).sum(-1))
    r_loc = c_mu - 0.9 * n_mu[:, None]
    r_var = c_sig.pow(2) + 0.81 * n_sig[:, None].pow(2) - 1.8 * k * c_sig * n_sig[:, None]
    kl_c = 0.5 * (r_var + r_loc.pow(2) - 1.0) - 0.5 * torch.log(r_var)
    # no kl_weight: rows stand for N_KL = B_KL rows; loss_kl is divided by N_E = B_E = 5
    extra = 2.0 * kl_c.mean(-1).sum() / 5
    torch.testing.assert_close(outs[1]["loss_kl"], outs[0]["loss_kl"] + extra, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("contrast, kwargs, match", [
    ({"num_contrast_actions": 0}, {}, "num_contrast_actions"),
    ({"kl_contrast_actions": -1}, {}, "kl_contrast_actions"),
    ({"kl_contrast_weight": -0.5}, {}, "kl_contrast_weight"),
    ({"kl_contrast_actions": 3}, {"prior_scale": lambda td: td["action"][..., 0].abs() + 1}, "constant reward prior"),
])
def test_invalid_continuous_arguments(contrast, kwargs, match):
    with pytest.raises(ValueError, match=match):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, **contrast), **kwargs)


def test_contrast_action_kl_needs_continuous_actions():
    with pytest.raises(ValueError, match="continuous-action encoder"):
        QVIRLLoss(QVIRLEncoder.mlp(OBS, 3, num_cells=(8,)), contrast=ContrastActions(action_spec=SPEC, kl_contrast_actions=4))


_Opaque = Opaque


@pytest.mark.parametrize("kl", ["meanfield", "full"])
@pytest.mark.parametrize("kl_contrast_actions", [0, 4])
def test_grouped_mlp_scoring_matches_the_generic_path(kl, kl_contrast_actions):
    """The factorised first layer, one grouped pass and the no-grad next-state argmax give the same
    loss terms and gradients as scoring every candidate of every group on an expanded TensorDict.
    The full KL runs in float64: its Cholesky of a kernel matrix (nugget 1e-4) amplifies float32
    rounding of the reordered sums to ~1e-3 in the gradients."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64 if kl == "full" else torch.float32)
    try:
        _grouped_vs_generic(kl, kl_contrast_actions)
    finally:
        torch.set_default_dtype(previous)


def _grouped_vs_generic(kl, kl_contrast_actions):
    from torchrl_qvirl import InputStandardizer

    spec = Bounded(low=SPEC.space.low.clone(), high=SPEC.space.high.clone(), shape=(ACT,), dtype=torch.get_default_dtype())
    torch.manual_seed(3)
    std = InputStandardizer(torch.randn(OBS), torch.rand(OBS) + 0.5)
    fast_enc = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(16, 16), activation="relu", standardizer=std)
    assert fast_enc.module.scores_candidate_groups
    slow_enc = QVIRLEncoder(_Opaque(fast_enc.module), in_keys=("observation", "action"), num_actions=None)
    contrast = ContrastActions(action_spec=spec, num_contrast_actions=12, kl_contrast_actions=kl_contrast_actions)
    fast, slow = QVIRLLoss(fast_enc, kl=kl, contrast=contrast), QVIRLLoss(slow_enc, kl=kl, contrast=contrast)
    data = TensorDict(expert=batch(8, seed=1), kl=batch(6, seed=2, terminated=False), batch_size=[])
    data["kl", "next", "terminated"][0] = True
    data = data.apply(lambda x: x.to(torch.get_default_dtype()) if x.is_floating_point() else x)
    outs, grads = [], []
    for loss in (fast, slow):
        torch.manual_seed(11)
        out = loss(data)
        total = out["loss_likelihood"] + out["loss_kl"]
        params = [p for p in loss.encoder_network_params.values(True, True) if p.requires_grad]
        grads.append(torch.autograd.grad(total, params))
        outs.append(out)
    for key in ("loss_likelihood", "loss_kl", "reward_loc_mean", "reward_scale_mean"):
        torch.testing.assert_close(outs[0][key], outs[1][key], rtol=1e-5, atol=1e-6)
    for g_fast, g_slow in zip(*grads):
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-4, atol=1e-6)


def test_bfloat16_encoder_matmuls_stay_close_and_train():
    """matmul_dtype='bfloat16': hidden layers under autocast, outputs float32 and within bf16's
    precision of the float32 network; the loss (full KL: a Cholesky in float32) trains."""
    torch.manual_seed(0)
    enc32 = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(32, 32), activation="relu")
    enc16 = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(32, 32), activation="relu", matmul_dtype="bfloat16")
    enc16.load_state_dict(enc32.state_dict())
    data = batch(20, seed=4)
    a, b = enc32(data.clone()), enc16(data.clone())
    for key in ("q_loc", "q_scale", "q_embedding"):
        assert b[key].dtype == torch.float32
        torch.testing.assert_close(b[key], a[key], rtol=5e-2, atol=5e-2)
    assert not torch.equal(a["q_loc"], b["q_loc"])  # bf16 did run
    loss = QVIRLLoss(enc16, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=10), kl="full")
    opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        out = loss(TensorDict(expert=batch(16, seed=5), kl=batch(16, seed=6), batch_size=[]))
        total = out["loss_likelihood"] + out["loss_kl"]
        first = total.item() if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert torch.isfinite(total) and total.item() < first


def test_matmul_dtype_is_validated():
    with pytest.raises(ValueError, match="matmul_dtype"):
        QVIRLEncoder.mlp(OBS, None, action_dim=ACT, matmul_dtype="float16")


def test_boundary_contrasts_put_the_next_state_argmax_on_the_box_vertices():
    """contrast_boundary_prob=1: every sampled coordinate sits on a face, so Eq. 6's argmax runs
    over the box's 4 vertices: μ_R = μ(s, a) − γ max_vertex μ(s', v) exactly (4000 draws hit all 4)."""
    data = batch(n=6)
    mu, _, _ = _Known()(data["observation"], data["action"])
    low, high = SPEC.space.low, SPEC.space.high
    vertices = torch.stack([torch.stack([x, y]) for x in (low[0], high[0]) for y in (low[1], high[1])])  # [4, 2]
    target = data["next", "observation"] @ _Known().weight.T
    max_vertex = (-(vertices[None] - target[:, None]).pow(2).sum(-1)).max(-1).values
    loss = QVIRLLoss(known_encoder(),
                     contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4000, contrast_boundary_prob=1.0),
                     gamma=0.9)
    torch.testing.assert_close(loss(data)["reward_loc_mean"], (mu - 0.9 * max_vertex).mean())
    uniform = QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4000),
                        gamma=0.9)
    assert uniform(data)["reward_loc_mean"] < (mu - 0.9 * max_vertex).mean() - 1e-3  # the interior beats the vertices


@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_contrast_boundary_prob_is_validated(value):
    with pytest.raises(ValueError, match="contrast_boundary_prob"):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC, contrast_boundary_prob=value))
    with pytest.raises(ValueError, match="continuous-action encoder"):
        QVIRLLoss(QVIRLEncoder.mlp(OBS, 3, num_cells=(8,)), contrast=ContrastActions(action_spec=SPEC, contrast_boundary_prob=0.5))


@pytest.mark.parametrize("name", ["action_spec", "num_contrast_actions", "kl_contrast_actions", "kl_contrast_weight",
                                  "kl_contrast_next", "proposal", "num_proposed_contrast", "num_next_candidates",
                                  "contrast_boundary_prob"])
def test_contrast_settings_are_one_grouped_argument(name):
    """The App. B.3 settings are ContrastActions' fields, not keywords of the loss; the group is frozen and
    checks its box."""
    import dataclasses

    assert name in {f.name for f in dataclasses.fields(ContrastActions)}
    with pytest.raises(TypeError, match=name):
        QVIRLLoss(known_encoder(), contrast=ContrastActions(action_spec=SPEC), **{name: None})
    contrast = ContrastActions(action_spec=SPEC)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(contrast, name, None)
    with pytest.raises(TypeError, match="Bounded"):
        ContrastActions(action_spec=object())
    with pytest.raises(TypeError, match="contrast must be a ContrastActions"):
        QVIRLLoss(known_encoder(), contrast={"action_spec": SPEC})
