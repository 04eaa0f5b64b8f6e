"""The one candidate sampler of continuous actions (App. B.3): uniform over the action box, with
optional atoms on its faces for envs that clip actions to the box."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_qvirl import ContinuousQVIRLActor, QVIRLEncoder
from torchrl_qvirl.modules.action_box import check_boundary_prob, uniform_box_actions

LOW, HIGH = torch.tensor([-1.0, -2.0, 0.0]), torch.tensor([1.0, 0.0, 5.0])


def _on_face(x):
    return (x == LOW) | (x == HIGH)


def test_uniform_draws_stay_inside_and_never_on_a_face():
    x = uniform_box_actions(LOW, HIGH, (50,), 40, generator=torch.Generator().manual_seed(0))
    assert x.shape == (50, 40, 3)
    assert bool(((x >= LOW) & (x <= HIGH)).all())
    assert not bool(_on_face(x).any())


@pytest.mark.parametrize("p", [0.25, 0.5, 1.0])
def test_boundary_prob_is_the_share_of_coordinates_on_a_face_split_evenly(p):
    x = uniform_box_actions(LOW, HIGH, (200,), 100, generator=torch.Generator().manual_seed(1), boundary_prob=p)
    n = x.numel()
    face = _on_face(x)
    share = face.float().mean().item()
    assert abs(share - p) < 4 * (p * (1 - p) / n) ** 0.5 + 1e-9
    low_share = (x == LOW).float().sum().item() / max(face.sum().item(), 1)
    assert abs(low_share - 0.5) < 0.02
    assert bool(((x >= LOW) & (x <= HIGH)).all())
    interior = x[~face]  # the rest is still uniform: mean at the middle of the box per coordinate
    if interior.numel():
        mid = ((LOW + HIGH) / 2).expand_as(x)[~face]
        width = (HIGH - LOW).expand_as(x)[~face]
        assert abs(((interior - mid) / width).mean().item()) < 0.02


def test_boundary_draws_are_reproducible_from_a_generator():
    a = uniform_box_actions(LOW, HIGH, (3,), 7, generator=torch.Generator().manual_seed(5), boundary_prob=0.5)
    b = uniform_box_actions(LOW, HIGH, (3,), 7, generator=torch.Generator().manual_seed(5), boundary_prob=0.5)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("value", [-0.01, 1.01, float("nan"), float("inf")])
def test_boundary_prob_out_of_range_is_refused(value):
    with pytest.raises(ValueError, match="boundary_prob must be in"):
        check_boundary_prob(value)
    with pytest.raises(ValueError, match="boundary_prob"):
        ContinuousQVIRLActor(QVIRLEncoder.mlp(2, None, action_dim=3, num_cells=(8,)),
                             spec=Bounded(LOW, HIGH, shape=(3,)), boundary_prob=value)


def test_actor_candidates_carry_the_faces_in_both_interaction_types():
    enc = QVIRLEncoder.mlp(2, None, action_dim=3, num_cells=(8,))
    actor = ContinuousQVIRLActor(enc, spec=Bounded(LOW, HIGH, shape=(3,)), num_candidates=400, boundary_prob=0.5)
    fixed = actor.module[0].fixed_candidates
    assert 0.4 < _on_face(fixed).float().mean().item() < 0.6
    plain = ContinuousQVIRLActor(enc, spec=Bounded(LOW, HIGH, shape=(3,)), num_candidates=400)
    assert not bool(_on_face(plain.module[0].fixed_candidates).any())
    td = TensorDict(observation=torch.randn(300, 2), batch_size=[300])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = actor(td.clone())["action"], actor(td.clone())["action"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    with set_exploration_type(ExplorationType.RANDOM):
        # one candidate set per state: the chosen actions sit on a face as often as argmax picks one
        draws = torch.stack([actor(td.clone())["action"] for _ in range(3)])
    assert bool(_on_face(draws).any()) and bool(((draws >= LOW) & (draws <= HIGH)).all())


def test_per_coordinate_boundary_prob_and_face_share():
    from torchrl_qvirl.modules.action_box import face_share

    prob = torch.tensor([1.0, 0.0, 0.5])
    x = uniform_box_actions(LOW, HIGH, (100,), 50, generator=torch.Generator().manual_seed(2), boundary_prob=prob)
    share = face_share(x.reshape(-1, 3), LOW, HIGH)
    assert share[0] == 1.0 and share[1] == 0.0 and abs(share[2].item() - 0.5) < 0.02
    demos = torch.tensor([[1.0, -1.9, 0.0], [-1.0, 0.0, 2.0], [0.3, -2.0, 5.0], [1.0, -0.5, 1.0]])
    torch.testing.assert_close(face_share(demos, LOW, HIGH), torch.tensor([0.75, 0.5, 0.5]))
    with pytest.raises(ValueError, match="face_share needs actions"):
        face_share(torch.zeros(0, 3), LOW, HIGH)
    with pytest.raises(ValueError, match="boundary_prob must be in"):
        check_boundary_prob(torch.tensor([0.5, 1.5]))


def test_tensor_boundary_prob_in_the_loss_and_the_actor():
    from torchrl_qvirl import ContrastActions, QVIRLLoss

    enc = QVIRLEncoder.mlp(2, None, action_dim=3, num_cells=(8,))
    spec = Bounded(LOW, HIGH, shape=(3,))
    prob = torch.tensor([1.0, 0.0, 0.0])
    loss = QVIRLLoss(enc, contrast=ContrastActions(action_spec=spec, contrast_boundary_prob=prob))
    assert "contrast_boundary_prob" in dict(loss.named_buffers())
    drawn = loss._uniform_actions((4,), 30)
    assert bool(_on_face(drawn)[..., 0].all()) and not bool(_on_face(drawn)[..., 1:].any())
    with pytest.raises(ValueError, match="entries, the action box"):
        QVIRLLoss(enc, contrast=ContrastActions(action_spec=spec, contrast_boundary_prob=torch.tensor([0.5, 0.5])))
    actor = ContinuousQVIRLActor(enc, spec=spec, num_candidates=50, boundary_prob=prob)
    fixed = actor.module[0].fixed_candidates
    assert bool(_on_face(fixed)[:, 0].all()) and not bool(_on_face(fixed)[:, 1:].any())


def test_demonstration_action_box_spans_the_demonstrations_within_the_env_box():
    from torchrl_qvirl.modules.action_box import action_box, demonstration_action_box, face_share

    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    actions = torch.tensor([[-0.02, 0.0], [0.02, 0.01], [0.0, 0.03]])
    box = demonstration_action_box(actions, spec)
    low, high = action_box(box)
    assert torch.allclose(low, torch.tensor([-0.02, 0.0])) and torch.allclose(high, torch.tensor([0.02, 0.03]))
    assert box.shape == spec.shape and box.dtype == spec.dtype
    # a controller saturating at its own limit has its actions on this box's faces
    assert torch.allclose(face_share(actions, low, high), torch.tensor([2 / 3, 2 / 3]))
    low, high = action_box(demonstration_action_box(actions, spec, margin=0.5))
    assert torch.allclose(low, torch.tensor([-0.04, -0.015])) and torch.allclose(high, torch.tensor([0.04, 0.045]))
    # an expert that spans the whole box gets it back; a margin never leaves it
    full = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.2, 0.3]])
    low, high = action_box(demonstration_action_box(full, spec, margin=0.3))
    assert torch.equal(low, -torch.ones(2)) and torch.equal(high, torch.ones(2))
    # a coordinate held constant keeps the env's range
    low, high = action_box(demonstration_action_box(torch.tensor([[0.0, 0.5], [0.1, 0.5]]), spec))
    assert torch.allclose(low, torch.tensor([0.0, -1.0])) and torch.allclose(high, torch.tensor([0.1, 1.0]))


@pytest.mark.parametrize("actions, margin, match", [
    (torch.zeros(0, 2), 0.0, "no demonstrated actions"),
    (torch.tensor([[0.0, float("nan")], [0.1, 0.2]]), 0.0, "NaN"),
    (torch.tensor([[0.0, 0.0], [0.1, 0.2]]), -0.1, "margin"),
])
def test_demonstration_action_box_bad_input(actions, margin, match):
    from torchrl_qvirl.modules.action_box import demonstration_action_box

    with pytest.raises(ValueError, match=match):
        demonstration_action_box(actions, Bounded(-torch.ones(2), torch.ones(2), shape=(2,)), margin=margin)


def test_exploration_noise_shrinks_with_the_box():
    """train_online's noise: σ·N(0, std²) projected onto the apprentice's box, std = box_noise_scale (the
    box's width over the env's): σ itself in the env's box (as TorchRL's AdditiveGaussianModule), σ × 0.02
    in a box 0.02 of the env's width."""
    from tensordict.nn import TensorDictModule

    from torchrl_qvirl.trainers.online import box_noise_scale, exploration_policy

    zero = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], 2), in_keys=["observation"], out_keys=["action"])
    td = TensorDict(observation=torch.zeros(20000, 1), batch_size=[20000])
    env_box = Bounded(torch.tensor([-20.0, -1.0]), torch.tensor([20.0, 1.0]), shape=(2,))
    narrow = Bounded(torch.tensor([-0.4, -0.02]), torch.tensor([0.4, 0.02]), shape=(2,))
    for box, expected in ((env_box, torch.tensor([0.3, 0.3])), (narrow, torch.tensor([0.3 * 0.02, 0.3 * 0.02]))):
        scale = box_noise_scale(box, env_box)
        with set_exploration_type(ExplorationType.RANDOM):
            action = exploration_policy(zero, box, 0.3, std=scale)(td.clone())["action"]
        low, high = box.space.low, box.space.high
        assert ((action >= low - 1e-7) & (action <= high + 1e-7)).all()
        assert torch.allclose(action.std(0), expected, rtol=0.05)  # clipping at 3.3 σ barely moves it
    with set_exploration_type(ExplorationType.RANDOM):  # std 1 (the default) draws what TorchRL's module draws
        torch.manual_seed(0)
        a = exploration_policy(zero, env_box, 0.3)(td[:5].clone())["action"]
        torch.manual_seed(0)
        b = exploration_policy(zero, env_box, 0.3, std=box_noise_scale(env_box, env_box))(td[:5].clone())["action"]
    assert torch.equal(a, b)


def test_action_box_transform_narrows_the_spec_and_clamps_what_reaches_the_env():
    """ActionBox: the env advertises [low, high] (random actions fall inside it), an action outside is clamped
    on its way to the env (the same next state as the clamped action), and a box outside the env's is refused."""
    from torchrl.envs import GymEnv, TransformedEnv

    from torchrl_qvirl.envs import ActionBox

    low, high = torch.tensor([-0.5]), torch.tensor([0.25])
    env = TransformedEnv(GymEnv("Pendulum-v1"), ActionBox(low, high))
    assert torch.equal(env.action_spec.space.low, low) and torch.equal(env.action_spec.space.high, high)
    assert torch.equal(env.base_env.action_spec.space.high, torch.tensor([2.0]))  # the env itself is unchanged
    actions = env.rollout(50)["action"]
    assert bool((actions >= low).all() & (actions <= high).all()) and actions.min() < 0 < actions.max()
    base = GymEnv("Pendulum-v1")
    base.set_seed(3)
    env.set_seed(3)
    clamped = base.step(base.reset().set("action", high.clone()))
    outside = env.step(env.reset().set("action", torch.tensor([1.7])))
    torch.testing.assert_close(outside["next", "observation"], clamped["next", "observation"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="not inside the env's box"):
        TransformedEnv(GymEnv("Pendulum-v1"), ActionBox(torch.tensor([-3.0]), high)).action_spec
    with pytest.raises(ValueError, match="2 coordinates"):
        TransformedEnv(GymEnv("Pendulum-v1"), ActionBox(torch.zeros(2) - 1, torch.ones(2))).action_spec
    with pytest.raises(ValueError, match="low < high"):
        ActionBox(torch.tensor([0.5]), torch.tensor([0.5]))
