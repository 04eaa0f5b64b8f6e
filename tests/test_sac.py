"""SAC experts for the MuJoCo tasks (Table 1): the actor, its checkpoint, and a tiny resumable run."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_qvirl.envs.mujoco import MUJOCO_ENVS, check_mujoco_env_name, make_mujoco_env
from torchrl_qvirl.experts.mujoco import load_sac_expert, make_sac_actor, save_sac_expert
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.sac import SACConfig, train_sac

TINY = dict(total_frames=600, frames_per_batch=200, init_random_frames=400, batch_size=32, num_cells=(16,),
            eval_interval_frames=200, buffer_size=1000)


def _score(actor) -> float:
    return float(sum(p.detach().abs().sum() for p in actor.parameters()))


def test_envs_and_actor():
    assert set(MUJOCO_ENVS) == {"Hopper-v4", "HalfCheetah-v4", "Walker2d-v4"}
    with pytest.raises(ValueError, match="supported"):
        check_mujoco_env_name("Ant-v4")
    env = make_mujoco_env("Hopper-v4", seed=0)
    actor = make_sac_actor("Hopper-v4", num_cells=(16,))
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = actor(td.clone())["action"]
        a2 = actor(td.clone())["action"]
    assert torch.equal(a1, a2) and a1.shape == (3,) and bool((a1.abs() <= 1).all())
    assert td["observation"].dtype == torch.float32


def test_checkpoint_round_trip(tmp_path):
    actor = make_sac_actor("Hopper-v4", num_cells=(8, 8))
    path = save_sac_expert(actor, tmp_path / "e.pt", {"env_name": "Hopper-v4", "num_cells": [8, 8]})
    loaded = load_sac_expert(path)
    for a, b in zip(actor.parameters(), loaded.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="lacks"):
        save_sac_expert(actor, tmp_path / "x.pt", {"env_name": "Hopper-v4"})
    torch.save({"format": "other"}, tmp_path / "y.pt")
    with pytest.raises(ValueError, match="not a SAC expert"):
        load_sac_expert(tmp_path / "y.pt")


def test_tiny_run_trains_and_resumes_from_its_checkpoint(tmp_path):
    ckpt = Checkpointer(tmp_path, every=50, tag="sac")
    actor, run = train_sac("Hopper-v4", SACConfig(**TINY), _score, seed=0, progress=False, checkpoint=ckpt)
    assert run["frames"] == 600 and run["updates"] == 2 * 200  # updates from the last warm-up batch on
    assert [h["frames"] for h in run["history"]] == [200, 400, 600]  # warm-up batches are scored too
    again, rerun = train_sac("Hopper-v4", SACConfig(**TINY), _score, seed=0, progress=False, checkpoint=ckpt)
    assert rerun["resumed_from"] == run["updates"] and rerun["history"] == run["history"]
    for a, b in zip(actor.parameters(), again.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="utd_ratio"):
        SACConfig(utd_ratio=0)


def test_a_resumed_run_ends_at_fewer_frames_or_trains_on_to_more(tmp_path):
    """The stopping point is not part of a run: resumed with fewer frames it ends at once with the best
    weights so far (no update); with more frames it trains on from the checkpoint."""
    ckpt = Checkpointer(tmp_path, every=50, tag="sac")
    actor, run = train_sac("Hopper-v4", SACConfig(**TINY), _score, seed=0, progress=False, checkpoint=ckpt)
    ended, short = train_sac("Hopper-v4", SACConfig(**{**TINY, "total_frames": 400}), _score, seed=0,
                             progress=False, checkpoint=ckpt)
    assert short["resumed_from"] == run["updates"] and short["updates"] == run["updates"]
    assert short["selected_at_frames"] == run["selected_at_frames"]
    for a, b in zip(actor.parameters(), ended.parameters()):
        assert torch.equal(a, b)
    longer, more = train_sac("Hopper-v4", SACConfig(**{**TINY, "total_frames": 1000}), _score, seed=0,
                             progress=False, checkpoint=ckpt)
    assert more["resumed_from"] == run["updates"] and more["updates"] == run["updates"] + 2 * 200
    assert more["frames"] == 1000 and [h["frames"] for h in more["history"]] == [200, 400, 600, 800, 1000]


def test_on_best_sees_each_new_best_with_its_weights(tmp_path):
    """on_best runs after an evaluation only when it beats the best so far, with those weights in the actor (eval
    mode): what it writes is the policy the run returns. Scores 1, 3, 2: calls at frames 200 and 400 only."""
    scores = iter([1.0, 3.0, 2.0])
    calls = []

    def on_best(actor, record):
        calls.append((record["frames"], record["score"], not actor.training,
                      [p.detach().clone() for p in actor.parameters()], len(record["history"])))

    actor, run = train_sac("Hopper-v4", SACConfig(**TINY), lambda a: next(scores), seed=0, progress=False,
                           on_best=on_best)
    assert [(f, s, ev, n) for f, s, ev, _, n in calls] == [(200, 1.0, True, 1), (400, 3.0, True, 2)]
    assert run["selected_at_frames"] == 400
    for a, b in zip(actor.parameters(), calls[-1][3]):
        assert torch.equal(a, b)
    assert not all(torch.equal(a, b) for a, b in zip(calls[0][3], calls[1][3]))  # trained in between


def test_snapshot_saves_the_medium_policy_and_its_replay(tmp_path):
    from torchrl_qvirl.data import load_demonstrations

    cfg = SACConfig(**TINY, snapshot_score=-1e9)  # the first evaluation takes it
    actor, run = train_sac("Hopper-v4", cfg, _score, seed=0, progress=False, snapshot_dir=tmp_path / "snap")
    note = __import__("json").loads((tmp_path / "snap" / "snapshot.json").read_text())
    assert note["frames"] == 200 and note["score"] == run["history"][0]["score"]
    policy = load_sac_expert(tmp_path / "snap" / "policy.pt")
    assert sum(p.numel() for p in policy.parameters()) == sum(p.numel() for p in actor.parameters())
    pool = load_demonstrations(tmp_path / "snap" / "replay")
    assert 0 < pool.batch_size[0] <= 200 and bool(pool["next", "done"][-1])  # complete trajectories only
    assert pool.batch_size[0] == note["replay_transitions"]
    with pytest.raises(ValueError, match="snapshot_score"):
        train_sac("Hopper-v4", SACConfig(**TINY), _score, snapshot_dir=tmp_path / "x")


def test_sac_on_any_box_env_with_a_postproc_that_rewrites_every_stored_batch():
    """create_env= trains on any continuous-action env (here Pendulum); postproc= sees every collected
    batch, warm-up included, before it is stored: the buffer holds only its rewards."""
    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl.envs.transforms import DoubleToFloat

    seen = []

    def relabel(batch):
        seen.append(batch.numel())
        return batch.set(("next", "reward"), torch.full_like(batch["next", "reward"], 7.0))

    def make_env(seed):
        env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
        env.set_seed(seed)
        return env

    scores = []

    def score(actor):  # sees the actor SAC trains: the library's TanhNormal actor on Pendulum's box
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(make_env(0).reset())["action"]
        scores.append(action.shape)
        return -float(len(scores))

    actor, run = train_sac("Pendulum", SACConfig(**TINY), score, seed=0, progress=False, create_env=make_env,
                           postproc=relabel)
    assert seen == [200, 200, 200] and run["frames"] == 600 and scores[0] == (1,)
    assert run["selected_at_frames"] == 200  # the best (first) score's weights come back
    with pytest.raises(ValueError, match="snapshot_dir"):
        train_sac("Pendulum", SACConfig(**TINY), score, create_env=make_env, snapshot_dir="x")


def test_sac_refuses_a_discrete_env_by_name():
    from torchrl.envs import GymEnv

    with pytest.raises(ValueError, match="CartPole: SAC needs a box action: continuous actions need a Bounded spec"):
        train_sac("CartPole", SACConfig(**TINY), _score, create_env=lambda s: GymEnv("CartPole-v1"))


def test_off_policy_loop_stores_the_postprocessed_batches_only():
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs import GymEnv, TransformedEnv
    from torchrl.envs.transforms import DoubleToFloat

    from torchrl_qvirl.modules import make_posterior_policy
    from torchrl_qvirl.trainers.off_policy import run_off_policy

    def make_env(seed):
        env = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
        env.set_seed(seed)
        return env

    actor = make_posterior_policy(3, make_env(0).action_spec, num_cells=(8,))
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16)
    sampled = []

    def update_step(batch):
        sampled.append(batch["next", "reward"].clone())
        return TensorDict(loss=torch.zeros(()))

    relabel = lambda b: b.set(("next", "reward"), b["next", "observation"][..., :1] * 0 + 3.0)  # noqa: E731
    run_off_policy(create_env=make_env, explore_policy=actor, actor=actor, update_step=update_step, buffer=buffer,
                   stateful={}, score=lambda a: 0.0, total_frames=300, frames_per_batch=100, init_random_frames=100,
                   updates_per_batch=2, eval_interval_frames=100, progress=False, postproc=relabel)
    assert len(buffer) == 300 and bool((buffer[:300]["next", "reward"] == 3.0).all())
    assert len(sampled) == 6 and all(bool((r == 3.0).all()) for r in sampled)
