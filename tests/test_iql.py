"""IQL on relabelled data (trainers/iql.py, data/relabelled_replay.py): TorchRL parity, the vmapped
members against separate runs, the Polyak step against SoftUpdate, evaluation that leaves training
alone, and a bit-identical resume after SIGKILL."""
from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import IQLLoss, SoftUpdate

from torchrl_qvirl.data import RelabelledReplay
from torchrl_qvirl.modules import make_posterior_policy
from torchrl_qvirl.trainers.iql import IQLConfig, iql_member_actor, make_iql_loss, polyak_update_, train_iql

ROOT = Path(__file__).resolve().parents[1]
OBS, ACT, N = 5, 2, 64
SPEC = Bounded(-torch.ones(ACT), torch.ones(ACT), shape=(ACT,))
SMALL = dict(num_cells=(16, 16), batch_size=8)


def _dataset(n=N, seed=0):
    g = torch.Generator().manual_seed(seed)
    terminated = torch.rand(n, 1, generator=g) < 0.05
    return TensorDict(observation=torch.randn(n, OBS, generator=g), action=torch.rand(n, ACT, generator=g) * 1.8 - 0.9,
                      traj_id=torch.arange(n) // 8,
                      next=TensorDict(observation=torch.randn(n, OBS, generator=g), reward=torch.randn(n, 1, generator=g),
                                      done=terminated.clone(), terminated=terminated, batch_size=[n]),
                      batch_size=[n])


def _params(loss):
    return TensorDict.from_module(loss).detach().clone()


def test_iql_loss_matches_torchrl_iql_with_soft_update_step_for_step():
    """make_iql_loss + polyak_update_ (explicit V(s') copy) gives TorchRL's own IQLLoss + SoftUpdate numbers."""
    cfg = IQLConfig(**SMALL)
    torch.manual_seed(3)
    ours = make_iql_loss(OBS, SPEC, cfg)
    # TorchRL's loss on the same networks, without the explicit value target
    reference = IQLLoss(copy.deepcopy(ours.actor_network), copy.deepcopy(ours.qvalue_network),
                        copy.deepcopy(ours.value_network), loss_function="l2", temperature=cfg.temperature,
                        expectile=cfg.expectile)
    reference.make_value_estimator(gamma=cfg.gamma)
    with torch.no_grad():  # the same starting values, in the reference's own tensors
        TensorDict.from_module(reference).update_(_params(ours).exclude("target_value_network_params"))
    updater = SoftUpdate(reference, tau=cfg.tau)
    opt_a, opt_b = torch.optim.Adam(ours.parameters(), 1e-3), torch.optim.Adam(reference.parameters(), 1e-3)
    replay = RelabelledReplay(_dataset(), _dataset()["next", "reward"].squeeze(-1), batch_size=8)
    for _ in range(5):
        batch = replay.sample()
        out_a, out_b = ours(batch.clone()), reference(batch.clone())
        for key in ("loss_actor", "loss_qvalue", "loss_value"):
            torch.testing.assert_close(out_a[key], out_b[key], rtol=0, atol=0)
        for opt, out in ((opt_a, out_a), (opt_b, out_b)):
            opt.zero_grad()
            (out["loss_actor"] + out["loss_qvalue"] + out["loss_value"]).backward()
            opt.step()
        polyak_update_(TensorDict.from_module(ours), cfg.tau)
        updater.step()
    torch.testing.assert_close(ours.target_qvalue_network_params.to_dict(), reference.target_qvalue_network_params.to_dict())
    torch.testing.assert_close(ours.target_value_network_params.to_dict(), ours.value_network_params.data.to_dict())


def test_polyak_step_is_soft_update_and_exact_targets_copy():
    torch.manual_seed(0)
    q = ValueOperator(MLP(in_features=OBS + ACT, out_features=1, num_cells=[8]), in_keys=["observation", "action"])
    v = ValueOperator(MLP(in_features=OBS, out_features=1, num_cells=[8]), in_keys=["observation"])
    loss = IQLLoss(make_posterior_policy(OBS, SPEC, num_cells=(8,)), q, v)
    updater = SoftUpdate(loss, tau=0.1)
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    expected = loss.target_qvalue_network_params.data.clone().lerp_(loss.qvalue_network_params.data, 0.1)
    params = TensorDict.from_module(loss)
    polyak_update_(params, 0.1)
    torch.testing.assert_close(loss.target_qvalue_network_params.data.to_dict(), expected.to_dict())
    updater.step()  # TorchRL's step from the same state would give the same as one more of ours
    again = expected.clone().lerp_(loss.qvalue_network_params.data, 0.1)
    torch.testing.assert_close(loss.target_qvalue_network_params.data.to_dict(), again.to_dict())


def test_vmapped_members_equal_separate_runs():
    """Two members (two reward columns, two seeds) in one vmapped step end where two single runs end."""
    data = _dataset()
    rewards = torch.stack([data["next", "reward"].squeeze(-1), -data["next", "reward"].squeeze(-1)])
    cfg = IQLConfig(iterations=6, **SMALL)
    together, _ = train_iql(RelabelledReplay(data, rewards, batch_size=8, seeds=[0, 1]), OBS, SPEC, cfg, seeds=[0, 1],
                            progress=False)
    for k in range(2):
        alone, _ = train_iql(RelabelledReplay(data, rewards[k], batch_size=8, seeds=[k]), OBS, SPEC, cfg, seeds=[k],
                             progress=False)
        a, b = _params(together[k]), _params(alone[0])
        for key in a.keys(True, True):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=f"member {k}: {key}")


def test_cosine_schedule_ends_at_zero_actor_lr_and_evaluation_leaves_training_alone():
    data = _dataset()
    cfg = IQLConfig(iterations=8, **SMALL)
    seen = []

    def evaluate(losses, step):  # draws from every RNG: training must not notice
        torch.rand(3), __import__("numpy").random.rand(), __import__("random").random()
        seen.append(step)
        actor = iql_member_actor(losses[0])
        with torch.no_grad():
            return {"action_norm": float(actor(TensorDict(observation=torch.zeros(1, OBS), batch_size=[1]))["action"].norm())}

    with_eval, stats = train_iql(RelabelledReplay(data, data["next", "reward"].squeeze(-1), batch_size=8), OBS, SPEC, cfg,
                                 seeds=[0], evaluate=evaluate, evaluate_every=3, progress=False)
    without, _ = train_iql(RelabelledReplay(data, data["next", "reward"].squeeze(-1), batch_size=8), OBS, SPEC, cfg,
                           seeds=[0], progress=False)
    assert seen == [3, 6, 8] and [e["iteration"] for e in stats["evaluations"]] == [3, 6, 8]
    assert stats["final_lrs"]["actor_network_params"] == pytest.approx(0.0, abs=1e-12)  # cosine to 0 at the last step
    assert stats["final_lrs"]["qvalue_network_params"] == stats["final_lrs"]["value_network_params"] == cfg.lr
    _, flat = train_iql(RelabelledReplay(data, data["next", "reward"].squeeze(-1), batch_size=8), OBS, SPEC,
                        IQLConfig(iterations=2, cosine_actor_lr=False, **SMALL), seeds=[0], progress=False)
    assert flat["final_lrs"]["actor_network_params"] == cfg.lr
    a, b = _params(with_eval[0]), _params(without[0])
    for key in a.keys(True, True):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_relabelled_replay_draws_each_members_own_column():
    data = _dataset()
    rewards = torch.stack([torch.arange(N, dtype=torch.float32), -torch.arange(N, dtype=torch.float32), torch.zeros(N)])
    replay = RelabelledReplay(data, rewards, batch_size=16, seeds=[4, 4, 5])
    batch = replay.sample()
    assert batch.batch_size == (3, 16) and batch["next", "reward"].shape == (3, 16, 1)
    # member 0's reward is its row index, so the rows it saw are known; member 1 (same seed) saw the same rows
    rows = batch["next", "reward"][0, :, 0].long()
    torch.testing.assert_close(batch["observation"][0], data["observation"][rows])
    torch.testing.assert_close(batch["next", "reward"][1, :, 0], -rows.float())
    assert not torch.equal(batch["observation"][2], batch["observation"][0])  # another seed, other rows
    state = replay.state_dict()
    after = replay.sample()
    replay.load_state_dict(state)
    torch.testing.assert_close(replay.sample()["observation"], after["observation"])


@pytest.mark.parametrize("bad, message", [
    (dict(rewards=torch.zeros(2, N - 1)), "one label per dataset row"),
    (dict(rewards=torch.full((N,), float("nan"))), "finite"),
    (dict(rewards=torch.zeros(N, dtype=torch.long)), "finite floats"),
    (dict(rewards=torch.zeros(2, N), seeds=[0]), "1 seeds for 2 reward columns"),
    (dict(rewards=torch.zeros(N), batch_size=0), "batch_size"),
])
def test_relabelled_replay_refuses_bad_input(bad, message):
    kwargs = dict(batch_size=8) | bad
    with pytest.raises(ValueError, match=message):
        RelabelledReplay(_dataset(), kwargs.pop("rewards"), **kwargs)
    with pytest.raises(KeyError, match="terminated"):
        RelabelledReplay(_dataset().exclude(("next", "terminated")), torch.zeros(N))


def test_train_iql_refuses_a_seed_count_that_does_not_match_the_members():
    with pytest.raises(ValueError, match="one network seed per member"):
        train_iql(RelabelledReplay(_dataset(), torch.zeros(2, N)), OBS, SPEC, IQLConfig(iterations=1), seeds=[0])
    with pytest.raises(ValueError, match="expectile"):
        IQLConfig(expectile=1.0)


_CHILD = textwrap.dedent("""
    import sys, time, torch
    sys.path.insert(0, {tests!r})
    from test_iql import _dataset, OBS, SPEC, SMALL
    from torchrl_qvirl.data import RelabelledReplay
    from torchrl_qvirl.trainers.checkpoint import Checkpointer
    from torchrl_qvirl.trainers.iql import IQLConfig, train_iql
    import torchrl_qvirl.trainers.iql as iql
    torch.set_num_threads(1)
    sleep = float(sys.argv[3])
    data = _dataset()
    rewards = torch.stack([data["next", "reward"].squeeze(-1), torch.ones(data.batch_size[0])])
    replay = RelabelledReplay(data, rewards, batch_size=8, seeds=[0, 0])
    ckpt = None if sys.argv[1] == "-" else Checkpointer(sys.argv[1], every=5, tag="iql-test")
    slow = lambda losses, step: (time.sleep(sleep), {{"step": float(step)}})[1]
    losses, stats = train_iql(replay, OBS, SPEC, IQLConfig(iterations=40, **SMALL), seeds=[0, 0], checkpoint=ckpt,
                              evaluate=slow, evaluate_every=1, progress=False)
    torch.save({{"params": [l.state_dict() for l in losses], "evaluations": stats["evaluations"],
                "resumed_from": stats["resumed_from"]}}, sys.argv[2])
""")


def _run(tmp_path, ckpt, out, sleep):
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests=str(ROOT / "tests")))
    return subprocess.Popen([sys.executable, str(script), ckpt, str(out), str(sleep)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_sigkill_then_resume_is_bit_identical(tmp_path):
    reference = _run(tmp_path, "-", tmp_path / "ref.pt", 0.0)
    assert reference.wait(timeout=300) == 0, reference.stderr.read()[-2000:]
    ckpt = tmp_path / "ckpt"
    proc = _run(tmp_path, str(ckpt), tmp_path / "out.pt", 0.05)
    deadline = time.time() + 300
    while not (ckpt / "checkpoint.pt").exists() or torch.load(ckpt / "checkpoint.pt", weights_only=False)["iteration"] < 10:
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = torch.load(ckpt / "checkpoint.pt", weights_only=False)["iteration"]
    assert 10 <= killed_at < 40
    resumed = _run(tmp_path, str(ckpt), tmp_path / "out.pt", 0.0)
    assert resumed.wait(timeout=300) == 0, resumed.stderr.read()[-2000:]
    ref, out = torch.load(tmp_path / "ref.pt", weights_only=False), torch.load(tmp_path / "out.pt", weights_only=False)
    assert out["resumed_from"] == killed_at
    assert [e["iteration"] for e in out["evaluations"]] == list(range(1, 41))  # the evaluations before the kill kept
    for a, b in zip(ref["params"], out["params"]):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key
