"""RBF kernel (Eq. 3) and the Q-posterior encoders (Sec. 3.1, App. D)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QPosteriorMLP, QVIRLEncoder, RBFKernel, TabularQPosterior
from torchrl_qvirl.modules.encoder import LOG_SCALE_MAX, LOG_SCALE_MIN


# ------------------------------------------------------------------ kernel
@pytest.mark.parametrize("lengthscale", [0.3, 1.0, 2.5])
def test_rbf_kernel_closed_form(lengthscale):
    gen = torch.Generator().manual_seed(0)
    x1 = torch.randn(2, 5, 4, generator=gen, dtype=torch.float64)
    x2 = torch.randn(2, 3, 4, generator=gen, dtype=torch.float64)
    kernel = RBFKernel(lengthscale).double()
    # log ℓ is stored in float32: ℓ is exact to float32 precision only
    assert kernel.lengthscale.item() == pytest.approx(lengthscale, rel=1e-6)
    ls = kernel.lengthscale.item()
    k = kernel(x1, x2)
    assert k.shape == (2, 5, 3)
    expected = torch.empty(2, 5, 3, dtype=torch.float64)
    for b in range(2):
        for i in range(5):
            for j in range(3):
                d2 = float(((x1[b, i] - x2[b, j]) ** 2).sum())
                expected[b, i, j] = math.exp(-d2 / (2 * ls**2))
    torch.testing.assert_close(k, expected, rtol=1e-12, atol=1e-14)
    assert ((k > 0) & (k <= 1)).all()


def test_rbf_kernel_diagonal_exactly_one_and_symmetric():
    x = torch.randn(7, 4) * 1e3  # large embeddings: the expanded ||x||² - 2x·y + ||y||² form would lose the diagonal
    k = RBFKernel(0.7)(x, x)
    assert torch.equal(k.diagonal(), torch.ones(7))
    assert torch.equal(k, k.T)
    dup = torch.stack([x[0], x[0]])
    assert torch.equal(RBFKernel()(dup, dup), torch.ones(2, 2))


def test_rbf_kernel_learnable_lengthscale_gets_gradient():
    kernel = RBFKernel(1.3, learnable=True)
    assert isinstance(kernel.log_lengthscale, torch.nn.Parameter)
    assert kernel.lengthscale.item() == pytest.approx(1.3)
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(1))
    kernel(x, x).sum().backward()
    # d/d log ℓ of exp(-d²/2ℓ²) = (d²/ℓ²) k > 0 off the diagonal
    assert kernel.log_lengthscale.grad is not None and kernel.log_lengthscale.grad > 0
    fixed = RBFKernel(1.3)
    assert not any(True for _ in fixed.parameters())
    assert "log_lengthscale" in dict(fixed.named_buffers())


def test_rbf_kernel_errors():
    with pytest.raises(ValueError, match="lengthscale"):
        RBFKernel(0.0)
    with pytest.raises(ValueError, match="embedding sizes"):
        RBFKernel()(torch.zeros(2, 3), torch.zeros(2, 4))


# ------------------------------------------------------------------ MLP encoder
def test_mlp_encoder_discrete_shapes_and_keys():
    enc = QVIRLEncoder.mlp(4, 3, embedding_dim=5, num_cells=(8, 8))
    assert enc.in_keys == ["observation"]
    assert enc.out_keys == ["q_loc", "q_scale", "q_embedding"]
    assert enc.num_actions == 3 and not enc.continuous
    td = enc(TensorDict(observation=torch.randn(2, 6, 4), batch_size=[2, 6]))
    assert td["q_loc"].shape == (2, 6, 3)
    assert td["q_scale"].shape == (2, 6, 3)
    assert td["q_embedding"].shape == (2, 6, 3, 5)
    assert (td["q_scale"] > 0).all()


def test_mlp_encoder_continuous_shapes_and_keys():
    enc = QVIRLEncoder.mlp(4, None, action_dim=2, embedding_dim=3, num_cells=(8,), action_key="act")
    assert enc.continuous and enc.num_actions is None
    assert enc.in_keys == ["observation", "act"]
    td = enc(TensorDict(observation=torch.randn(6, 4), act=torch.rand(6, 2), batch_size=[6]))
    assert td["q_loc"].shape == (6,)
    assert td["q_scale"].shape == (6,)
    assert td["q_embedding"].shape == (6, 3)
    # candidate actions [B, N, act] against one observation [B, obs]
    net = enc.module
    loc, scale, emb = net(torch.randn(6, 4), torch.rand(6, 10, 2))
    assert loc.shape == (6, 10) and scale.shape == (6, 10) and emb.shape == (6, 10, 3)
    with pytest.raises(ValueError, match="action_dim"):
        QVIRLEncoder.mlp(4, None)


def test_mlp_encoder_custom_observation_key_and_activation():
    enc = QVIRLEncoder.mlp(2, 2, observation_key=("agent", "obs"), activation="relu", num_cells=(4,))
    assert enc.in_keys == [("agent", "obs")]
    td = TensorDict({("agent", "obs"): torch.randn(3, 2)}, batch_size=[3])
    assert enc(td)["q_loc"].shape == (3, 2)
    assert any(isinstance(m, torch.nn.ReLU) for m in enc.modules())
    with pytest.raises(ValueError, match="activation"):
        QVIRLEncoder.mlp(2, 2, activation="gelu")


@pytest.mark.parametrize("init_scale", [0.05, 1.0, 7.0])
def test_mlp_init_scale_honoured(init_scale):
    torch.manual_seed(0)
    net = QPosteriorMLP(4, 3, embedding_dim=2, num_cells=(8, 8), init_scale=init_scale)
    last = net.body[-1]
    bias = last.bias.view(3, 4)
    torch.testing.assert_close(bias[:, 1], torch.full((3,), math.log(init_scale)))
    with torch.no_grad():
        last.weight.zero_()  # the output is then the bias alone: σ_Q = init_scale exactly
    _, scale, _ = net(torch.randn(5, 4))
    torch.testing.assert_close(scale, torch.full((5, 3), init_scale))
    with pytest.raises(ValueError, match="init_scale"):
        QPosteriorMLP(4, 3, init_scale=0.0)


def test_scale_is_clamped():
    net = TabularQPosterior(2, 2)
    with torch.no_grad():
        net.log_scale.copy_(torch.tensor([[100.0, -100.0], [0.0, 0.0]]))
    _, scale, _ = net(torch.tensor([0, 1]))
    torch.testing.assert_close(scale[0], torch.tensor([math.exp(LOG_SCALE_MAX), math.exp(LOG_SCALE_MIN)]))
    assert torch.isfinite(scale).all()


# ------------------------------------------------------------------ tabular encoder
def test_tabular_encoder_shapes_and_init_scale():
    enc = QVIRLEncoder.tabular(5, 3, embedding_dim=2, init_scale=0.4, generator=torch.Generator().manual_seed(0))
    assert enc.num_actions == 3 and not enc.continuous
    states = torch.tensor([0, 4, 2, 2])
    td = enc(TensorDict(observation=states, batch_size=[4]))
    assert td["q_loc"].shape == (4, 3)
    assert td["q_scale"].shape == (4, 3)
    assert td["q_embedding"].shape == (4, 3, 2)
    torch.testing.assert_close(td["q_scale"], torch.full((4, 3), 0.4))
    assert torch.equal(td["q_loc"], torch.zeros(4, 3))
    loc, scale, emb = enc.module.table()
    assert loc.shape == (5, 3) and scale.shape == (5, 3) and emb.shape == (5, 3, 2)
    torch.testing.assert_close(td["q_embedding"], emb[states])
    # the generator makes the embedding initialisation reproducible
    again = QVIRLEncoder.tabular(5, 3, embedding_dim=2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.module.embedding, enc.module.embedding)
    with pytest.raises(ValueError, match="init_scale"):
        TabularQPosterior(3, 2, init_scale=-1.0)


def test_tabular_accepts_one_hot_and_integer_states():
    net = TabularQPosterior(4, 2, embedding_dim=3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        net.loc.copy_(torch.arange(8.0).reshape(4, 2))
    states = torch.tensor([3, 0, 1])
    by_index = net(states)
    by_column = net(states.unsqueeze(-1))
    by_float = net(torch.eye(4)[states])
    for other in (by_column, by_float):
        for a, b in zip(by_index, other):
            assert torch.equal(a, b)
    assert torch.equal(by_index[0], torch.tensor([[6.0, 7.0], [0.0, 1.0], [2.0, 3.0]]))


def test_tabular_accepts_bool_one_hot_states():
    """The docstring promises bool one-hot states ``[*B, S]``."""
    net = TabularQPosterior(4, 2, embedding_dim=3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        net.loc.copy_(torch.arange(8.0).reshape(4, 2))
    states = torch.tensor([3, 0, 1])
    by_index = net(states)
    by_bool = net(torch.eye(4, dtype=torch.bool)[states])
    for a, b in zip(by_index, by_bool):
        assert torch.equal(a, b)


def test_tabular_rejects_wrong_one_hot_size():
    net = TabularQPosterior(4, 2)
    with pytest.raises(ValueError, match="one-hot"):
        net(torch.eye(5)[:2])
    with pytest.raises(ValueError, match="one-hot"):
        net(torch.zeros(3, 3, dtype=torch.bool))


def test_action_standardizer_maps_the_box_before_the_network():
    """A continuous encoder with action_standardizer(c, h) scores a as the same network scores (a − c) / h,
    both in its forward and in the grouped candidate scoring; from_build_config rebuilds it."""
    from torchrl_qvirl import InputStandardizer

    torch.manual_seed(0)
    centre, half = torch.tensor([0.01, -0.02]), torch.tensor([0.02, 0.03])
    scaled = QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8, 8), action_standardizer=InputStandardizer(centre, half))
    plain = QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8, 8))
    plain.module.module.load_state_dict(scaled.module.module.state_dict())
    obs, act = torch.randn(5, 3), centre + half * (2 * torch.rand(5, 2) - 1)
    out = scaled(TensorDict(observation=obs, action=act, batch_size=[5]))
    ref = plain(TensorDict(observation=obs, action=(act - centre) / half, batch_size=[5]))
    torch.testing.assert_close(out["q_loc"], ref["q_loc"])
    torch.testing.assert_close(out["q_scale"], ref["q_scale"])
    candidates = centre + half * (2 * torch.rand(5, 4, 2) - 1)
    (loc, _, _), = scaled.module.score_candidate_groups([(obs, candidates)])
    (ref_loc, _, _), = plain.module.score_candidate_groups([(obs, (candidates - centre) / half)])
    torch.testing.assert_close(loc, ref_loc)
    rebuilt = QVIRLEncoder.from_build_config(scaled.build_config)
    rebuilt.load_state_dict(scaled.state_dict())
    torch.testing.assert_close(rebuilt(TensorDict(observation=obs, action=act, batch_size=[5]))["q_loc"], out["q_loc"])
    with pytest.raises(ValueError, match="action_standardizer needs a continuous encoder"):
        QVIRLEncoder.mlp(3, 2, action_standardizer=InputStandardizer(centre, half))
