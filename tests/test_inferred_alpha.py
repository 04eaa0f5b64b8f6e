"""Inferred rationality (Sec. 5.1): ``QVIRLLoss(alpha="learn")`` puts a log-normal
q(α) = LogNormal(m, s²) on the Boltzmann α of Eq. 9, with a log-normal prior, trained with the Q posterior."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.functional import meanfield_log_prob_at
from torchrl_qvirl.trainers import fit_tabular_qvirl
from torchrl_qvirl.trainers.ensemble import VmappedLoss
from torchrl_qvirl.trainers.update import sum_losses

ROOT = Path(__file__).resolve().parents[1]
OBS, ACT, N = 4, 3, 16


def _script():
    spec = importlib.util.spec_from_file_location("inferred_alpha_script", ROOT / "scripts" / "inferred_alpha.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _batch(n=N, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=torch.randn(n, OBS, generator=gen),
        action=torch.randint(ACT, (n,), generator=gen),
        next=TensorDict(observation=torch.randn(n, OBS, generator=gen),
                        terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        batch_size=[n],
    )


def _encoder(seed=0):
    torch.manual_seed(seed)
    return QVIRLEncoder.mlp(OBS, ACT, num_cells=(16,))


def test_learnt_alpha_outputs_and_gradients():
    loss = QVIRLLoss(_encoder(), alpha="learn", num_expert=100)
    out = loss(_batch())
    assert {"loss_alpha_kl", "alpha_mean", "alpha_log_scale"} <= set(out.keys())
    assert set(loss.out_keys) == set(out.keys())
    assert not out["alpha_mean"].requires_grad and not out["alpha_log_scale"].requires_grad
    sum_losses(out).backward()
    for p in (loss.log_alpha_loc, loss.log_alpha_log_scale):
        assert p.grad is not None and torch.isfinite(p.grad) and p.grad != 0
    names = dict(loss.named_parameters())
    assert "log_alpha_loc" in names and "log_alpha_log_scale" in names
    # defaults: q(α) = LogNormal(log 1, 0.1²), p(α) = LogNormal(0, 1²)
    assert float(loss.log_alpha_loc.detach()) == 0.0
    assert math.isclose(float(loss.log_alpha_log_scale.detach().exp()), 0.1, rel_tol=1e-6)
    assert math.isclose(float(out["alpha_mean"]), math.exp(0.1**2 / 2), rel_tol=1e-6)


def test_fixed_alpha_is_unchanged():
    """A number alpha: no new parameters or outputs, and the same numbers as an explicit alpha."""
    plain = QVIRLLoss(_encoder(), num_expert=100)
    assert not any("alpha" in n for n, _ in plain.named_parameters())
    assert not any("alpha" in n for n, _ in plain.named_buffers())
    out = plain(_batch())
    assert not any("alpha" in k for k in out.keys())
    assert "loss_alpha_kl" not in plain.out_keys
    with pytest.raises(RuntimeError, match="alpha='learn'"):
        plain.alpha_posterior()


def test_alpha_kl_matches_hand_computation():
    m, s, m0, s0, n_expert = 0.3, 0.25, -0.2, 0.7, 50
    loss = QVIRLLoss(_encoder(), alpha="learn", alpha_prior_loc=m0, alpha_prior_scale=s0, num_expert=n_expert)
    with torch.no_grad():
        loss.log_alpha_loc.fill_(m)
        loss.log_alpha_log_scale.fill_(math.log(s))
    out = loss(_batch())
    # KL(LogNormal(m, s²) || LogNormal(m0, s0²)) = KL(N(m, s²) || N(m0, s0²))
    kl = math.log(s0 / s) + (s**2 + (m - m0) ** 2) / (2 * s0**2) - 0.5
    assert math.isclose(float(out["loss_alpha_kl"].detach()), kl / n_expert, rel_tol=1e-5)
    # and torch's own log-normal KL (by Monte Carlo: E_q[log q - log p])
    q, p = loss.alpha_posterior(), torch.distributions.LogNormal(m0, s0)
    x = q.sample((200_000,))
    assert math.isclose(float((q.log_prob(x) - p.log_prob(x)).mean()), kl, abs_tol=0.01)
    assert math.isclose(float(out["alpha_mean"]), math.exp(m + s**2 / 2), rel_tol=1e-5)
    assert math.isclose(float(out["alpha_log_scale"]), math.log(s), rel_tol=1e-5)
    low, high = loss.alpha_interval(0.9)
    assert math.isclose(low, math.exp(m - 1.6448536 * s), rel_tol=1e-5)
    assert math.isclose(high, math.exp(m + 1.6448536 * s), rel_tol=1e-5)
    assert float(q.cdf(torch.tensor(high)) - q.cdf(torch.tensor(low))) == pytest.approx(0.9, abs=1e-5)


def test_narrow_q_alpha_matches_fixed_alpha():
    """q(α) = LogNormal(log 2, tiny²) gives the likelihood and KL of alpha=2.0 (same encoder)."""
    encoder = _encoder()
    fixed = QVIRLLoss(encoder, alpha=2.0, num_expert=100)
    learnt = QVIRLLoss(encoder, alpha="learn", num_expert=100)
    with torch.no_grad():
        learnt.log_alpha_loc.fill_(math.log(2.0))
        learnt.log_alpha_log_scale.fill_(math.log(1e-6))
    batch = _batch()
    a, b = fixed(batch), learnt(batch)
    torch.testing.assert_close(b["loss_likelihood"], a["loss_likelihood"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(b["loss_kl"], a["loss_kl"])
    # -ELBO / N_E is the sum of the three terms
    total = b["loss_likelihood"] + b["loss_kl"] + b["loss_alpha_kl"]
    torch.testing.assert_close(sum_losses(b), total)


def test_likelihood_accepts_tensor_alpha():
    loc, scale = torch.randn(5, ACT), torch.rand(5, ACT) + 0.1
    corr, idx = torch.ones(5, ACT), torch.randint(ACT, (5,))
    torch.testing.assert_close(meanfield_log_prob_at(loc, scale, corr, idx, torch.tensor(1.5)),
                               meanfield_log_prob_at(loc, scale, corr, idx, 1.5))
    with pytest.raises(ValueError, match="alpha must be positive"):
        meanfield_log_prob_at(loc, scale, corr, idx, 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(alpha="lern"), "positive number or 'learn'"),
        (dict(alpha=None), "positive number or 'learn'"),
        (dict(alpha=-1.0), "alpha must be positive"),
        (dict(alpha=0.0), "alpha must be positive"),
        (dict(alpha=True), "alpha must be positive"),
        (dict(alpha=2.0, alpha_prior_loc=0.0), "only apply with alpha='learn'"),
        (dict(alpha=1.0, alpha_init=2.0), "only apply with alpha='learn'"),
        (dict(alpha="learn", alpha_prior_scale=0.0), "alpha_prior_scale must be positive"),
        (dict(alpha="learn", alpha_init=-1.0), "alpha_init must be positive"),
        (dict(alpha="learn", alpha_prior_loc=float("nan")), "alpha_prior_loc must be finite"),
    ],
)
def test_alpha_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QVIRLLoss(_encoder(), **kwargs)


def test_alpha_interval_validates_level():
    loss = QVIRLLoss(_encoder(), alpha="learn", alpha_init=3.0)
    assert math.isclose(float(loss.log_alpha_loc.detach()), math.log(3.0), rel_tol=1e-6)
    with pytest.raises(ValueError, match="level"):
        loss.alpha_interval(1.0)


def test_vmapped_members_learn_their_own_alpha():
    losses = [QVIRLLoss(_encoder(k), alpha="learn", alpha_init=1.0 + k, num_expert=100) for k in range(3)]
    vm = VmappedLoss(losses)
    out = vm(torch.stack([_batch(seed=k) for k in range(3)]))
    assert out["loss_alpha_kl"].shape == (3,)
    torch.testing.assert_close(out["alpha_mean"], torch.tensor([1.0, 2.0, 3.0]) * math.exp(0.1**2 / 2))
    sum_losses(out).backward()
    assert vm.params["log_alpha_loc"].grad.shape == (3,)
    with pytest.raises(RuntimeError, match="randomness='error' forbids"):
        VmappedLoss(losses, randomness="error")(torch.stack([_batch(seed=k) for k in range(3)]))


def test_fit_tabular_learn_alpha_passes_through_and_keeps_threads():
    script = _script()
    mdp, prior_loc, prior_scale = script.scaled_d1(0.2, "d1")
    demos = script.boltzmann_demonstrations(mdp, 2.0, 50, torch.Generator().manual_seed(0))
    torch.set_num_threads(1)
    fit = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, demos, prior_loc, prior_scale,
                            alpha="learn", alpha_prior_loc=0.5, alpha_prior_scale=0.5, iterations=3)
    assert torch.get_num_threads() == 1
    assert float(fit.loss.alpha_prior_loc) == 0.5 and float(fit.loss.alpha_prior_scale) == 0.5
    assert isinstance(fit.alpha_posterior, torch.distributions.LogNormal)
    assert "alpha_mean" in fit.history[-1] and "alpha_posterior" in fit.summary()
    again = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, demos, prior_loc, prior_scale,
                              alpha="learn", alpha_prior_loc=0.5, alpha_prior_scale=0.5, iterations=3)
    assert float(again.alpha_posterior.loc) == float(fit.alpha_posterior.loc)  # seeded α draws
    fixed = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, demos, prior_loc, prior_scale, iterations=3)
    assert fixed.alpha_posterior is None and "alpha_posterior" not in fixed.summary()
    with pytest.raises(ValueError, match="only apply with alpha='learn'"):
        fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, demos, prior_loc, prior_scale,
                          alpha=1.0, alpha_prior_scale=2.0, iterations=1)


def test_gridworld_inferred_alpha_orders_the_experts():
    """The inferred-rationality experiment, one seed: Boltzmann experts at α = 0.5, 2, 5 on the D.1 gridworld
    (true reward × 0.2, so that the Q-gaps sit on the 1/α scale), 300 transitions each, reward prior
    at the true reward's scale (D.1's prior scaled alike). E_q[α] orders the experts; each is
    within a factor 2 of the truth (scripts/inferred_alpha.py runs 5 seeds and checks coverage)."""
    script = _script()
    means = [script.experiment(alpha, seed=0, num_demos=300, iterations=800)["alpha_mean"] for alpha in (0.5, 2.0, 5.0)]
    assert means[0] < means[1] < means[2], means
    for mean, alpha in zip(means, (0.5, 2.0, 5.0)):
        assert 0.5 < mean / alpha < 2.0, means
