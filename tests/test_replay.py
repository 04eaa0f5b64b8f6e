"""QVIRLReplay: expert batch + stratified KL batch (expert / unlabelled / online) whose
``kl_weight`` makes Σ kl_weight·f an unbiased estimate of Σ_{KL set} f."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl import QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import SOURCES, QVIRLReplay

OBS, ACT = 2, 3


def transitions(n, offset=0.0, seed=0, with_traj=True):
    """[n] transitions; ``observation[:, 0] = offset + row`` identifies each row (and is the f below)."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.stack([offset + torch.arange(n, dtype=torch.float32), torch.randn(n, generator=gen)], -1)
    data = dict(
        observation=obs,
        action=torch.randint(ACT, (n,), generator=gen),
        next=TensorDict(
            observation=obs + 0.1 * torch.randn(n, OBS, generator=gen),
            terminated=torch.rand(n, 1, generator=gen) < 0.2,
            batch_size=[n],
        ),
    )
    if with_traj:
        data["traj_id"] = torch.zeros(n, dtype=torch.long)
    return TensorDict(data, batch_size=[n])


def f(rows):
    return rows["observation"][..., 0].double()


def test_sources_order():
    assert SOURCES == ("expert", "unlabelled", "online")


def test_expert_only_kl_batch():
    expert = transitions(40)
    rb = QVIRLReplay(expert, batch_size=16, seed=0)
    assert rb.num_expert == 40 and rb.num_kl == 40 and rb.sizes() == {"expert": 40}
    out = rb.sample()
    assert out["expert"].batch_size == (16,) and out["kl"].batch_size == (16,)
    kl = out["kl"]
    assert (kl["source"] == 0).all()
    assert torch.allclose(kl["kl_weight"], torch.full((16,), 40 / 16))
    assert kl["kl_weight"].dtype == torch.float32
    # rows are real expert rows
    assert set(f(kl).long().tolist()) <= set(range(40))
    assert set(f(out["expert"]).long().tolist()) <= set(range(40))
    assert "index" not in out["expert"].keys() and "_weight" not in kl.keys()


def test_kl_batch_size_defaults_to_batch_size_and_can_differ():
    rb = QVIRLReplay(transitions(40), batch_size=8, kl_batch_size=24, seed=0)
    out = rb.sample()
    assert out["expert"].batch_size == (8,) and out["kl"].batch_size == (24,)
    assert torch.allclose(out["kl"]["kl_weight"], torch.full((24,), 40 / 24))


@pytest.mark.parametrize("kl_batch", [16, 13, 64])
def test_mixed_proportions(kl_batch):
    expert, unlabelled = transitions(10), transitions(300, offset=1000.0, seed=1)
    rb = QVIRLReplay(expert, unlabelled=unlabelled, batch_size=8, kl_batch_size=kl_batch,
                     proportions={"expert": 1, "unlabelled": 3}, seed=0)
    assert rb.num_expert == 10 and rb.num_kl == 310
    kl = rb.sample_kl()
    n_e = round(kl_batch / 4)
    assert kl.batch_size == (kl_batch,)
    src = kl["source"]
    assert int((src == 0).sum()) == n_e and int((src == 1).sum()) == kl_batch - n_e
    is_unl = f(kl) >= 1000
    assert (is_unl == (src == SOURCES.index("unlabelled"))).all()
    w = kl["kl_weight"]
    assert torch.allclose(w[src == 0], torch.full((n_e,), 10 / n_e))
    assert torch.allclose(w[src == 1], torch.full((kl_batch - n_e,), 300 / (kl_batch - n_e)))
    # the expert sample itself is expert-only
    assert (f(rb.sample()["expert"]) < 1000).all()


def test_default_proportions_equal_over_sources():
    rb = QVIRLReplay(transitions(10), unlabelled=transitions(30, offset=1000.0), batch_size=8, kl_batch_size=10)
    assert rb.proportions == {"expert": 1.0, "unlabelled": 1.0}
    src = rb.sample_kl()["source"]
    assert int((src == 0).sum()) == 5 and int((src == 1).sum()) == 5


def test_zero_proportion_source_is_left_out():
    rb = QVIRLReplay(transitions(10), unlabelled=transitions(30, offset=1000.0), batch_size=8,
                     proportions={"unlabelled": 1.0})
    assert rb.proportions == {"expert": 0.0, "unlabelled": 1.0}
    assert rb.num_kl == 30 and rb.num_expert == 10
    kl = rb.sample_kl()
    assert (kl["source"] == 1).all() and torch.allclose(kl["kl_weight"], torch.full((8,), 30 / 8))


def test_kl_weights_unbiased_for_the_kl_set_sum():
    """E[Σ_rows kl_weight · f] = Σ_{KL set} f, within Monte Carlo error, for a mix whose per-source
    weights differ (10/6 vs 300/6 ... here 3 sources of sizes 10, 60, 25)."""
    expert = transitions(10)
    unlabelled = transitions(60, offset=100.0, seed=1)
    online = transitions(25, offset=-50.0, seed=2, with_traj=False)
    rb = QVIRLReplay(expert, unlabelled=unlabelled, online_capacity=100, batch_size=4, kl_batch_size=12,
                     proportions={"expert": 1, "unlabelled": 1, "online": 2}, seed=5)
    rb.extend_online(online)
    truth = float(f(expert).sum() + f(unlabelled).sum() + f(online).sum())
    # a naive N_KL / B_KL weight on every row would be biased
    counts = torch.stack([(rb.sample_kl()["source"] == i).sum() for i in range(3)]).tolist()
    assert counts == [3, 3, 6]
    naive = 95 / 12 * (3 * 4.5 + 3 * 129.5 + 6 * -38.0)
    assert abs(naive - truth) > 100
    est = []
    for _ in range(1000):
        kl = rb.sample_kl()
        est.append(float((kl["kl_weight"].double() * f(kl)).sum()))
    est = torch.tensor(est, dtype=torch.float64)
    se = float(est.std() / math.sqrt(est.numel()))
    assert abs(float(est.mean()) - truth) < 4 * se, (float(est.mean()), truth, se)
    assert se < 0.02 * abs(truth)


def test_kl_segments_are_consecutive_rows_and_weights_stay_unbiased():
    """kl_segment_length=L: each source's rows come in runs of L consecutive stored transitions
    (wrapping at the storage end), counts per source are unchanged and Σ kl_weight·f is still
    unbiased (every row keeps inclusion probability B_i / N_i)."""
    expert, online = transitions(10), transitions(25, offset=-50.0, seed=2, with_traj=False)
    rb = QVIRLReplay(expert, online_capacity=100, batch_size=4, kl_batch_size=12,
                     proportions={"expert": 1, "online": 2}, seed=5, kl_segment_length=3)
    rb.extend_online(online)
    truth = float(f(expert).sum() + f(online).sum())
    est = []
    for _ in range(1000):
        kl = rb.sample_kl()
        for i, (src, n) in enumerate([(0, 10), (2, 25)]):
            rows = f(kl[kl["source"] == src])
            assert rows.numel() == (4 if src == 0 else 8)
            base = 0.0 if src == 0 else -50.0
            pos = (rows - base).long()
            step = (pos.view(-1)[1:] - pos.view(-1)[:-1]) % n
            within = torch.ones_like(step, dtype=torch.bool)
            within[2::3] = False  # a new segment starts after every third row
            assert (step[within] == 1).all(), pos
        est.append(float((kl["kl_weight"].double() * f(kl)).sum()))
    est = torch.tensor(est, dtype=torch.float64)
    se = float(est.std() / math.sqrt(est.numel()))
    assert abs(float(est.mean()) - truth) < 4 * se, (float(est.mean()), truth, se)


def test_every_active_source_sampled_and_kl_batch_size_kept():
    """Lopsided proportions: each non-empty source with a positive proportion still gets a row and
    the KL batch keeps B_KL rows.

    BUG (replay.py, ``_kl_counts``): the non-last sources get ``max(1, round(...))`` rows and the
    last one ``B_KL - assigned``, which can be <= 0; it is then silently dropped. Here expert gets
    10, unlabelled 1 (the max(1, .)) and online -1 -> dropped: an 11-row batch (B_KL = 10) that
    never contains online rows although ``num_kl`` counts them, so Σ kl_weight·KL is biased."""
    rb = QVIRLReplay(transitions(10), unlabelled=transitions(30, offset=100.0), online_capacity=10, batch_size=4,
                     kl_batch_size=10, proportions={"expert": 100, "unlabelled": 1, "online": 1}, seed=0)
    rb.extend_online(transitions(5, offset=500.0, with_traj=False))
    assert rb.num_kl == 45
    kl = rb.sample_kl()
    assert sorted(set(kl["source"].tolist())) == [0, 1, 2]
    assert kl.batch_size == (10,)


def test_online_storage_empty_then_grows():
    expert = transitions(20)
    rb = QVIRLReplay(expert, online_capacity=50, batch_size=8, seed=0)
    assert rb.proportions == {"expert": 1.0, "online": 1.0}
    assert rb.num_kl == 20 and rb.sizes() == {"expert": 20, "online": 0}
    kl = rb.sample_kl()  # online empty: all KL rows from the expert, weights renormalised
    assert kl.batch_size == (8,) and (kl["source"] == 0).all()
    assert torch.allclose(kl["kl_weight"], torch.full((8,), 20 / 8))
    rb.extend_online(transitions(12, offset=500.0, with_traj=False).reshape(3, 4))  # flattened
    assert rb.num_kl == 32 and rb.num_expert == 20 and rb.sizes()["online"] == 12
    kl = rb.sample_kl()
    src = kl["source"]
    assert int((src == 0).sum()) == 4 and int((src == 2).sum()) == 4
    assert ((f(kl) >= 500) == (src == 2)).all()
    assert torch.allclose(kl["kl_weight"][src == 2], torch.full((4,), 12 / 4))
    assert torch.allclose(kl["kl_weight"][src == 0], torch.full((4,), 20 / 4))
    # keys only in the expert rows (traj_id) are dropped from the mixed batch
    assert "traj_id" not in kl.keys()
    rb.extend_online(transitions(60, offset=500.0, with_traj=False))  # past capacity: a ring buffer
    assert rb.num_kl == 70 and rb.num_expert == 20


def test_sampling_deterministic_given_seed():
    def draws(seed):
        rb = QVIRLReplay(transitions(50), unlabelled=transitions(50, offset=100.0), batch_size=8, seed=seed)
        return [rb.sample() for _ in range(3)]

    a, b, c = draws(3), draws(3), draws(4)
    assert all((x == y).all() for x, y in zip(a, b))
    assert not all(torch.equal(f(x["expert"]), f(y["expert"])) for x, y in zip(a, c))


@pytest.mark.parametrize("mixed", [False, True], ids=["expert-only", "expert+unlabelled+online"])
def test_state_dict_round_trip_resumes_sampling(mixed):
    """A fresh object (other seed) loading the state dict draws the same next samples.

    BUG (mixed case): TorchRL's ``ReplayBuffer.load_state_dict`` gives every buffer a *new*
    ``torch.Generator`` with the saved state, so after :meth:`QVIRLReplay.load_state_dict` the
    sources no longer share ``self.generator``: each restarts from the same RNG state and the
    draws differ from the original's (one shared stream)."""
    expert, unlabelled = transitions(30), transitions(40, offset=100.0)
    kwargs = dict(batch_size=6, kl_batch_size=9)
    if mixed:
        kwargs |= dict(unlabelled=unlabelled, online_capacity=20)
    rb = QVIRLReplay(expert, seed=11, **kwargs)
    if mixed:
        rb.extend_online(transitions(7, offset=500.0, with_traj=False))
    for _ in range(4):
        rb.sample()
    state = rb.state_dict()
    if mixed:  # the online storage (capacity 20) is saved by its 7 filled rows only
        online = state["sources"]["online"]["_storage"]["_storage"]
        assert {v.shape[0] for v in online.values() if isinstance(v, torch.Tensor)} == {7}
    fresh = QVIRLReplay(expert, seed=999, **kwargs)  # other seed, empty online storage
    fresh.load_state_dict(state)
    assert fresh.sizes() == rb.sizes()
    assert fresh.num_kl == rb.num_kl == (77 if mixed else 30)
    for _ in range(3):
        x, y = rb.sample(), fresh.sample()
        assert x["kl"].batch_size == (9,)
        assert f(x["expert"]).tolist() == f(y["expert"]).tolist()
        assert f(x["kl"]).tolist() == f(y["kl"]).tolist()
        assert (x == y).all()


def test_load_state_dict_mismatched_sources():
    rb = QVIRLReplay(transitions(10), online_capacity=5)
    other = QVIRLReplay(transitions(10))
    with pytest.raises(ValueError, match="checkpoint sources"):
        other.load_state_dict(rb.state_dict())


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(proportions={"unlabelled": 1.0}), "not configured"),
        (dict(proportions={"online": 1.0}), "not configured"),
        (dict(proportions={"expert": -1.0}), "non-negative"),
        (dict(proportions={"expert": 0.0}), "positive one"),
        (dict(batch_size=0), "batch_size must be positive"),
        (dict(online_capacity=-1), "online_capacity"),
        (dict(kl_segment_length=0), "kl_segment_length"),
        # BUG: same ``numel() == 0`` check as for the expert set (see test_empty_expert_rejected)
        (dict(unlabelled=transitions(5)[:0]), "unlabelled transitions are empty"),
    ],
)
def test_bad_configs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        QVIRLReplay(transitions(10), **kwargs)


def test_negative_proportion_with_positive_other():
    with pytest.raises(ValueError, match="non-negative"):
        QVIRLReplay(transitions(10), unlabelled=transitions(10), proportions={"expert": 1.0, "unlabelled": -0.5})


def test_empty_expert_rejected():
    """BUG: ``expert.numel() == 0`` never holds (``TensorDict.numel()`` is at least 1 in tensordict
    0.15.7), so an empty expert set reaches ``extend`` and fails with an IndexError."""
    with pytest.raises(ValueError, match="non-empty"):
        QVIRLReplay(transitions(10)[:0])


def test_extend_online_without_storage():
    rb = QVIRLReplay(transitions(10))
    with pytest.raises(RuntimeError, match="no online storage"):
        rb.extend_online(transitions(3))


# ------------------------------------------------------------------ feeding QVIRLLoss
def _loss(num_expert, num_kl=None):
    torch.manual_seed(0)
    enc = QVIRLEncoder.mlp(OBS, ACT, num_cells=(8,))
    return QVIRLLoss(enc, num_expert=num_expert, num_kl=num_kl)


def test_sample_feeds_qvirl_loss_and_kl_uses_weights():
    expert, unlabelled = transitions(10), transitions(300, offset=3.0, seed=1)
    rb = QVIRLReplay(expert, unlabelled=unlabelled, batch_size=8, kl_batch_size=12,
                     proportions={"expert": 1, "unlabelled": 1}, seed=0)
    loss = _loss(rb.num_expert)
    sample = rb.sample()
    out = loss(sample)
    assert torch.isfinite(out["loss_likelihood"]) and torch.isfinite(out["loss_kl"])
    out["loss_kl"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.parameters())

    kl = sample["kl"]
    # the KL is a weighted sum over rows: splitting the KL batch by source adds up
    parts = [loss(TensorDict(expert=sample["expert"], kl=kl[kl["source"] == s]))["loss_kl"] for s in (0, 1)]
    torch.testing.assert_close(out["loss_kl"], parts[0] + parts[1])
    # the weights are what matters: scaling them scales loss_kl; removing them falls back to N_KL / B
    doubled = kl.clone()
    doubled["kl_weight"] = 2 * kl["kl_weight"]
    torch.testing.assert_close(loss(TensorDict(expert=sample["expert"], kl=doubled))["loss_kl"], 2 * out["loss_kl"])
    unweighted = loss(TensorDict(expert=sample["expert"], kl=kl.exclude("kl_weight")))["loss_kl"]
    w_e, w_u = 10 / 6, 300 / 6
    # with per-source weights, loss_kl = (w_e Σ_e KL + w_u Σ_u KL) / N_E ; without, Σ KL / N_E
    p_e = parts[0].detach() / w_e
    p_u = parts[1].detach() / w_u
    torch.testing.assert_close(unweighted.detach(), p_e + p_u)
    assert not torch.isclose(unweighted, out["loss_kl"])


def test_expert_only_weights_match_num_kl():
    """Expert-only sampling: the weighted KL equals QVIRLLoss's own N_KL / B_KL scaling with N_KL = N_E."""
    rb = QVIRLReplay(transitions(40), batch_size=16, seed=2)
    sample = rb.sample()
    weighted = _loss(40)(sample)
    scaled = _loss(40, num_kl=40)(TensorDict(expert=sample["expert"], kl=sample["kl"].exclude("kl_weight")))
    torch.testing.assert_close(weighted["loss_kl"], scaled["loss_kl"])
    torch.testing.assert_close(weighted["loss_likelihood"], scaled["loss_likelihood"])


def test_kl_effective_size_fixes_the_total_kl_weight():
    """kl_effective_size=S: Σ kl_weight = S whatever the storage sizes, the sources' relative
    weights (N_i / B_i) unchanged."""
    from tensordict import TensorDict

    def rows(n, start=0):
        return TensorDict(observation=torch.arange(start, start + n, dtype=torch.float32).unsqueeze(-1), batch_size=[n])

    plain = QVIRLReplay(rows(50), online_capacity=1000, kl_batch_size=10, proportions={"expert": 0.5, "online": 0.5}, seed=0)
    fixed = QVIRLReplay(rows(50), online_capacity=1000, kl_batch_size=10, proportions={"expert": 0.5, "online": 0.5}, seed=0,
                        kl_effective_size=25.0)
    for size in (100, 700):
        for rb in (plain, fixed):
            rb.extend_online(rows(size - len(rb.sources["online"]), 1000))
        a, b = plain.sample_kl(), fixed.sample_kl()
        assert a["kl_weight"].sum().item() == pytest.approx(50 + size)
        assert b["kl_weight"].sum().item() == pytest.approx(25.0)
        torch.testing.assert_close(b["kl_weight"] / a["kl_weight"], torch.full((10,), 25.0 / (50 + size)))
    with pytest.raises(ValueError, match="kl_effective_size"):
        QVIRLReplay(rows(5), kl_effective_size=0.0)
