"""Reward labels of an offline dataset (data/reward_labels.py), SEABO's reward (envs/seabo_reward.py), the
reward-recovery figures (record/reward_recovery.py) and recipes/mujoco_iql.py's config checks."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import (label_rewards, load_reward_labels, return_range_scale, save_reward_labels,
                                top_return_trajectories, trajectory_returns)
from torchrl_qvirl.envs import QVIRLReward, SEABOReward
from torchrl_qvirl.record.reward_recovery import reward_recovery, spearman
from torchrl_qvirl.trainers.config_check import ConfigError

ROOT = Path(__file__).resolve().parents[1]
OBS, ACT = 4, 2


def _dataset(n=40, seed=0, traj_len=8):
    g = torch.Generator().manual_seed(seed)
    done = (torch.arange(n) % traj_len == traj_len - 1).unsqueeze(-1)
    return TensorDict(observation=torch.randn(n, OBS, generator=g), action=torch.rand(n, ACT, generator=g) * 2 - 1,
                      traj_id=torch.arange(n) // traj_len, step=torch.arange(n) % traj_len,
                      next=TensorDict(observation=torch.randn(n, OBS, generator=g), reward=torch.randn(n, 1, generator=g),
                                      done=done, terminated=torch.zeros(n, 1, dtype=torch.bool), truncated=done.clone(),
                                      batch_size=[n]),
                      batch_size=[n])


def _continuous_loss():
    torch.manual_seed(0)
    spec = Bounded(-torch.ones(ACT), torch.ones(ACT), shape=(ACT,))
    encoder = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, embedding_dim=3, num_cells=(8,))
    return QVIRLLoss(encoder, gamma=0.9, num_expert=10,
                     contrast=ContrastActions(action_spec=spec, num_contrast_actions=5))


@pytest.mark.parametrize("mode", ["mean", "lcb"])
def test_labels_equal_qvirl_reward_transition_by_transition(mode):
    """Chunked, seeded labelling = the transform called on each transition in turn after the same seed
    (continuous actions: the next-state candidates are drawn in the same order)."""
    data, loss = _dataset(), _continuous_loss()
    transform = QVIRLReward(loss, mode=mode, kappa=1.5)
    labels = label_rewards(data, transform, chunk_size=1, seed=7)
    torch.manual_seed(7)
    one_by_one = torch.stack([transform(data[i:i + 1].clone())["next", "reward"].reshape(()) for i in range(40)])
    torch.testing.assert_close(labels, one_by_one)
    # any chunking labels the same transitions with the same posterior: the draws differ, the values barely
    chunked = label_rewards(data, transform, chunk_size=16, seed=7)
    assert chunked.shape == (40,) and torch.isfinite(chunked).all()
    before = torch.get_rng_state()
    again = label_rewards(data, transform, chunk_size=16, seed=7)
    torch.testing.assert_close(again, chunked)  # seeded: the same labels whatever ran before
    assert torch.equal(torch.get_rng_state(), before)  # and the caller's RNG untouched
    assert not torch.equal(data["next", "reward"].reshape(-1), labels)  # the dataset's column is not overwritten


def test_label_rewards_names_non_finite_labels_and_empty_data():
    data = _dataset()

    def broken(td):
        td.get("next").set("reward", torch.full((td.batch_size[0], 1), float("nan")))
        return td

    with pytest.raises(ValueError, match="40 non-finite labels"):
        label_rewards(data, broken)
    with pytest.raises(ValueError, match="non-empty"):
        label_rewards(data[:0], broken)


def test_seabo_reward_equals_brute_force_nearest_neighbour():
    demo, data = _dataset(n=16, seed=1), _dataset(n=40, seed=2)
    reward = SEABOReward(demo, alpha=2.0, beta=0.7)
    keys = lambda td: torch.cat([td["observation"], td["action"], td["next", "observation"]], -1).double()  # noqa: E731
    d = torch.cdist(keys(data), keys(demo)).min(-1).values
    expected = (2.0 * torch.exp(-0.7 * d / ACT)).float()
    got = label_rewards(data, reward, chunk_size=7)
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(reward.distance(data), d, rtol=1e-9, atol=1e-9)
    assert torch.allclose(label_rewards(demo, reward), torch.full((16,), 2.0))  # on the demonstration itself: d = 0


def test_seabo_reward_refuses_bad_settings_and_mismatched_transitions():
    demo = _dataset(n=8)
    with pytest.raises(ValueError, match="beta must be a finite number > 0"):
        SEABOReward(demo, beta=0.0)
    bad = demo.clone()
    bad["observation"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        SEABOReward(bad)
    reward = SEABOReward(demo)
    wider = TensorDict(observation=torch.zeros(2, OBS + 1), action=torch.zeros(2, ACT),
                       next=TensorDict(observation=torch.zeros(2, OBS + 1), batch_size=[2]), batch_size=[2])
    with pytest.raises(ValueError, match="features"):
        reward(wider)
    with pytest.raises(KeyError, match="lack"):
        reward(demo.exclude(("next", "observation")))


def test_trajectory_returns_scale_and_top_trajectory():
    data = _dataset()
    rewards = torch.zeros(40)
    rewards[16:24] = 1.0   # trajectory 2: return 8
    rewards[0:8] = -0.5    # trajectory 0: return -4
    ids, returns = trajectory_returns(data, rewards)
    assert ids.tolist() == [0, 1, 2, 3, 4] and returns.tolist() == [-4.0, 0.0, 8.0, 0.0, 0.0]
    assert return_range_scale(data, rewards) == pytest.approx(1000.0 / 12.0)
    top = top_return_trajectories(data, rewards=rewards)
    assert top["traj_id"].unique().tolist() == [2] and top.batch_size[0] == 8
    assert top_return_trajectories(data, 2, rewards=rewards)["traj_id"].unique().tolist() == [1, 2]
    with pytest.raises(ValueError, match="same return"):
        return_range_scale(data, torch.ones(40))
    with pytest.raises(ValueError, match="5 complete trajectories, 6 asked for"):
        top_return_trajectories(data, 6, rewards=rewards)
    # an unfinished trajectory (no done row) never competes
    cut = data[:20]
    assert top_return_trajectories(cut, rewards=rewards[:20])["traj_id"].unique().tolist() == [1]


def test_saved_labels_round_trip_and_refuse_other_settings(tmp_path):
    labels = torch.linspace(-1, 1, 40)
    save_reward_labels(tmp_path, "seabo", labels, {"alpha": 1.0, "beta": 0.5})
    torch.testing.assert_close(load_reward_labels(tmp_path, "seabo", num_transitions=40, provenance={"beta": 0.5}), labels)
    assert load_reward_labels(tmp_path, "qvirl_mean-seed0") is None
    with pytest.raises(ValueError, match="other settings.*beta"):
        load_reward_labels(tmp_path, "seabo", provenance={"beta": 1.0})
    with pytest.raises(ValueError, match="40 labels for a dataset of 41"):
        load_reward_labels(tmp_path, "seabo", num_transitions=41)
    (tmp_path / "broken.pt").write_bytes(b"not a torch file")
    with pytest.raises(RuntimeError, match="broken.pt: unreadable reward labels"):
        load_reward_labels(tmp_path, "broken")


def test_reward_recovery_rank_correlations():
    data = _dataset()
    true = data["next", "reward"].reshape(-1)
    perfect = reward_recovery(data, 3 * true + 1)
    assert perfect["transition_spearman"] == pytest.approx(1.0) and perfect["return_spearman"] == pytest.approx(1.0)
    flipped = reward_recovery(data, -true)
    assert flipped["transition_spearman"] == pytest.approx(-1.0) and flipped["trajectories"] == 5
    assert np.isnan(spearman(torch.ones(5), torch.arange(5.0)))
    with pytest.raises(ValueError, match="one size"):
        spearman(torch.ones(3), torch.ones(4))


def _iql_cfg(tmp_path, *overrides):
    cfg = OmegaConf.load(ROOT / "recipes" / "config" / "mujoco_iql.yaml")
    pool = tmp_path / "datasets" / "Hopper-v4-medium"
    if not pool.exists():  # a small dataset with Hopper's 11-wide observations (the check reads its metadata)
        data = _dataset()
        data.set("observation", torch.zeros(data.batch_size[0], 11)).set(("next", "observation"), torch.zeros(data.batch_size[0], 11))
        data.memmap(prefix=str(pool), num_threads=0)
    base = [f"dataset_dir={tmp_path / 'datasets'}", f"results_dir={tmp_path / 'out'}", f"labels_dir={tmp_path / 'l'}",
            f"models_dir={tmp_path / 'm'}"]
    return OmegaConf.merge(cfg, OmegaConf.from_dotlist(base + list(overrides)))


def test_mujoco_iql_config_refuses_every_problem_before_work(tmp_path):
    sys.path.insert(0, str(ROOT / "recipes"))
    from mujoco_iql_utils import check_config

    check_config(_iql_cfg(tmp_path))  # the defaults pass
    cfg = _iql_cfg(tmp_path, "rewards=[qvirl_mean,seabbo,qvirl_mean]", "seeds=[0,0]", "dataset=medium-replay",
                   "iql.expectile=1.5", "demonstration=best")
    cfg = OmegaConf.merge(cfg, OmegaConf.create({"iql": {"iteration": 5}, "evals": {"episodes": 3}}))
    with pytest.raises(ConfigError) as err:
        check_config(cfg)
    text = str(err.value)
    for expected in ("rewards[1]='seabbo'", "rewards=", "repeated entries", "seeds=[0, 0]: repeated seeds",
                     "no medium-replay dataset", "iql.expectile=1.5", "demonstration='best'",
                     "iql.iteration: unknown key (did you mean iql.iterations?)", "evals: unknown key (did you mean eval?)"):
        assert expected in text, (expected, text)
    # SEABO's per-row table is free-form, but its entries are checked
    check_config(OmegaConf.merge(_iql_cfg(tmp_path / "b"), OmegaConf.create({"seabo": {"Walker2d-v4-medium": {"alpha": 2.0, "beta": 0.3}}})))
    with pytest.raises(ConfigError, match="seabo.Walker2d-v4-medium.beta"):
        check_config(OmegaConf.merge(_iql_cfg(tmp_path / "c"), OmegaConf.create({"seabo": {"Walker2d-v4-medium": {"alpha": 2.0, "beta": -1}}})))
