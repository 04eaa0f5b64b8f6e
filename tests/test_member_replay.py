"""MemberReplay: K members' strictly-batch batches in one draw, each member's rows from its own data."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import MemberReplay, QVIRLReplay
from torchrl_qvirl.trainers.ensemble import VmappedLoss


def member_data(n, member, seed=0):
    """[n] transitions; ``observation[:, 0]`` = row index and ``member`` = member + 1 (0 would be padding)."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.stack([torch.arange(n, dtype=torch.float32), torch.randn(n, generator=gen)], -1)
    return TensorDict(
        observation=obs,
        action=torch.randint(3, (n,), generator=gen),
        member=torch.full((n,), member + 1),
        next=TensorDict(observation=obs + 0.1, terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        batch_size=[n],
    )


SIZES = (5, 40, 17)


def test_rows_come_from_each_members_own_data_never_padding():
    replay = MemberReplay([member_data(n, k) for k, n in enumerate(SIZES)], batch_size=32, seed=0)
    for _ in range(50):
        batch = replay.sample()
        assert batch.batch_size == (3,) and batch["expert"].batch_size == (3, 32) and batch["kl"].batch_size == (3, 32)
        for k, n in enumerate(SIZES):
            for part in ("expert", "kl"):
                rows = batch[part][k]
                assert (rows["member"] == k + 1).all()          # padded rows carry 0
                assert (rows["observation"][:, 0] < n).all()


def test_kl_rows_are_weighted_expert_rows():
    replay = MemberReplay([member_data(n, k) for k, n in enumerate(SIZES)], batch_size=8)
    kl = replay.sample()["kl"]
    assert torch.allclose(kl["kl_weight"], torch.tensor(SIZES, dtype=torch.float32).unsqueeze(-1).expand(3, 8) / 8)
    assert (kl["source"] == 0).all()  # SOURCES[0] == "expert", as QVIRLReplay tags them


def test_draws_are_uniform_with_replacement():
    n, b = 5, 64
    replay = MemberReplay([member_data(n, 0)], batch_size=b, seed=1)
    counts = torch.zeros(n)
    for _ in range(200):
        rows = replay.sample()["expert"][0]["observation"][:, 0].long()
        counts += torch.bincount(rows, minlength=n)
    expected = 200 * b / n
    assert ((counts - expected).abs() / expected < 0.08).all(), counts


def test_state_dict_resumes_the_same_draws():
    data = [member_data(n, k) for k, n in enumerate(SIZES)]
    replay = MemberReplay(data, batch_size=16, seed=3)
    replay.sample()
    state = replay.state_dict()
    expected = replay.sample()
    other = MemberReplay(data, batch_size=16, seed=99)
    other.load_state_dict(state)
    assert (other.sample() == expected).all()
    with pytest.raises(ValueError, match="member sizes"):
        MemberReplay(data[:2], batch_size=16).load_state_dict(state)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="at least one"):
        MemberReplay([])
    with pytest.raises(ValueError, match="member 1: .*non-empty"):
        MemberReplay([member_data(3, 0), member_data(0, 1)])
    with pytest.raises(ValueError, match="member 1's demonstrations have keys"):
        MemberReplay([member_data(3, 0), member_data(3, 1).exclude("member")])
    with pytest.raises(ValueError, match="batch_size"):
        MemberReplay([member_data(3, 0)], batch_size=0)


def test_feeds_a_vmapped_loss_like_stacked_qvirl_replays():
    """Member k's loss on the MemberReplay batch equals its loss on the same rows drawn its own way."""
    torch.manual_seed(0)
    data = [member_data(n, k).exclude("member") for k, n in enumerate(SIZES)]
    losses = [QVIRLLoss(QVIRLEncoder.mlp(2, 3, num_cells=(8,)), num_expert=n) for n in SIZES]
    vloss = VmappedLoss(losses)
    batch = MemberReplay(data, batch_size=8).sample()
    out = vloss(batch)
    for k in range(3):
        single = losses[k](batch[k])
        assert torch.allclose(out["loss_likelihood"][k], single["loss_likelihood"], atol=1e-6)
        assert torch.allclose(out["loss_kl"][k], single["loss_kl"], atol=1e-6)
    # the KL term of one member matches QVIRLReplay's weighting for the same rows (Σ w KL, w = N / B)
    reference = QVIRLReplay(data[1], batch_size=8).sample()
    assert set(reference["kl"].keys()) >= {"kl_weight", "source"}
    assert torch.allclose(reference["kl"]["kl_weight"], batch["kl"][1]["kl_weight"])


def test_same_rows_as_qvirl_replays_seeded_per_member():
    """Member k's rows are those of QVIRLReplay(demos_k, seed=1000 * seed + k), index for index (the
    committed classic-control sweeps were made with one QVIRLReplay per member)."""
    data = [member_data(n, k) for k, n in enumerate(SIZES)]
    replay = MemberReplay(data, batch_size=16, seed=2)
    singles = [QVIRLReplay(d, batch_size=16, seed=2000 + k) for k, d in enumerate(data)]
    for _ in range(3):
        batch = replay.sample()
        for k, single in enumerate(singles):
            ref = single.sample()
            for part in ("expert", "kl"):
                assert torch.equal(batch[part][k]["observation"], ref[part]["observation"])
            assert torch.equal(batch["kl"][k]["kl_weight"], ref["kl"]["kl_weight"])
