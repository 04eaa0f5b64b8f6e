"""Demonstration pools: validation (one test per failure mode), memmap/.npz I/O, trajectory draws
and the committed CartPole expert pool."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.tensor_specs import Bounded, Categorical, OneHot, Unbounded

from torchrl_qvirl.data import (
    NPZ_KEYS,
    REQUIRED_KEYS,
    DemonstrationError,
    concat_rollouts,
    load_demonstrations,
    sample_trajectories,
    save_demonstrations,
    trajectory_ids,
    validate_demonstrations,
)

ROOT = Path(__file__).resolve().parents[1]
OBS = 3
OBS_SPEC = Unbounded(shape=(OBS,), dtype=torch.float32)
ACT_SPEC = Categorical(2)


def make_pool(lengths=(3, 2, 4), obs_dim=OBS, num_actions=2, seed=0, first_id=0) -> TensorDict:
    """Valid pool: trajectories of ``lengths`` (ids first_id, first_id+1, ...); each ends with
    ``terminated`` except the last, which ends ``truncated``; inside one, each row's next observation
    is the next row's observation."""
    gen = torch.Generator().manual_seed(seed)
    n = sum(lengths)
    traj = torch.cat([torch.full((t,), first_id + i, dtype=torch.long) for i, t in enumerate(lengths)])
    step = torch.cat([torch.arange(t) for t in lengths])
    ends = torch.cumsum(torch.tensor(lengths), 0) - 1
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    truncated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[ends[:-1]] = True
    truncated[ends[-1]] = True
    observation = torch.randn(n, obs_dim, generator=gen)
    action = torch.randint(num_actions, (n,), generator=gen)
    next_observation = torch.randn(n, obs_dim, generator=gen)
    inside = torch.ones(n, dtype=torch.bool)
    inside[ends] = False  # rows whose next row continues their trajectory: the observations chain
    next_observation[:-1][inside[:-1]] = observation[1:][inside[:-1]]
    return TensorDict(
        observation=observation,
        action=action,
        next=TensorDict(
            observation=next_observation,
            reward=torch.randn(n, 1, generator=gen),
            terminated=terminated,
            truncated=truncated,
            done=terminated | truncated,
            batch_size=[n],
        ),
        traj_id=traj,
        step=step,
        batch_size=[n],
    )


def validate(td, **kwargs):
    kwargs.setdefault("observation_spec", OBS_SPEC)
    kwargs.setdefault("action_spec", ACT_SPEC)
    return validate_demonstrations(td, **kwargs)


def test_valid_pool_passes_and_is_returned_unchanged():
    td = make_pool()
    assert validate(td) is td


# ------------------------------------------------------------------ one test per failure
def test_empty_pool():
    td = make_pool()[:0]
    with pytest.raises(DemonstrationError, match=r"empty \(0 transitions\)"):
        validate(td)


def test_not_one_batch_dim():
    td = make_pool((3, 3)).reshape(2, 3)
    with pytest.raises(DemonstrationError, match=r"one batch dim.*\(2, 3\)"):
        validate(td)


@pytest.mark.parametrize("key", REQUIRED_KEYS, ids=lambda k: k if isinstance(k, str) else ".".join(k))
def test_missing_key(key):
    td = make_pool().exclude(key)
    name = key if isinstance(key, str) else ".".join(key)
    with pytest.raises(DemonstrationError, match="missing the keys") as err:
        validate(td)
    assert repr(name) in str(err.value)  # e.g. "['next.reward']"


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("key,row", [("observation", 4), (("next", "observation"), 7), (("next", "reward"), 2)])
def test_non_finite_names_key_and_row(key, row, value):
    td = make_pool()
    bad = td.get(key).clone()
    bad[row, -1] = value
    td.set(key, bad)
    name = key if isinstance(key, str) else ".".join(key)
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == f"'{name}' has a NaN/inf at row {row}"


def test_non_finite_reports_first_bad_row():
    td = make_pool()
    td["observation"][6, 0] = float("nan")
    td["observation"][2, 1] = float("inf")
    with pytest.raises(DemonstrationError, match=r"'observation' has a NaN/inf at row 2$"):
        validate(td)


@pytest.mark.parametrize("key", ["observation", ("next", "observation")])
def test_observation_shape_vs_spec(key):
    td = make_pool()
    n = td.batch_size[0]
    # the wrong shape is a property of the whole column, not of one row
    td = td.exclude(key)
    td.set(key, torch.zeros(n, OBS + 1))
    name = key if isinstance(key, str) else ".".join(key)
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == f"'{name}' rows have shape ({OBS + 1},), the spec expects ({OBS},)"


def test_observation_dtype_vs_spec():
    td = make_pool()
    td.set("observation", td["observation"].double())
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == "'observation' has dtype torch.float64, the spec expects torch.float32"


def test_action_dtype_vs_spec():
    td = make_pool()
    td.set("action", td["action"].int())
    with pytest.raises(DemonstrationError, match=r"'action' has dtype torch.int32, the spec expects torch.int64"):
        validate(td)


@pytest.mark.parametrize("flag", ["terminated", "truncated", "done"])
def test_flag_dtype_must_be_bool(flag):
    td = make_pool()
    td.set(("next", flag), td["next", flag].to(torch.uint8))
    with pytest.raises(DemonstrationError, match=rf"'next.{flag}' must be bool, got torch.uint8"):
        validate(td)


def test_categorical_action_out_of_range_shows_row():
    td = make_pool()
    td["action"][5] = 2
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == "'action' at row 5 is 2, outside the 2 actions [0, 1]"


def test_categorical_action_negative_shows_row():
    td = make_pool()
    td["action"][1] = -1
    with pytest.raises(DemonstrationError, match=r"'action' at row 1 is -1, outside the 2 actions"):
        validate(td)


def _one_hot_pool(dtype):
    td = make_pool()
    td.set("action", torch.nn.functional.one_hot(td["action"], 2).to(dtype))
    return td


@pytest.mark.parametrize("dtype", [torch.bool, torch.long])
def test_one_hot_action_valid(dtype):
    validate(_one_hot_pool(dtype), action_spec=OneHot(2, dtype=dtype))


@pytest.mark.parametrize("dtype", [torch.bool, torch.long])
def test_one_hot_action_two_hot_shows_row(dtype):
    td = _one_hot_pool(dtype)
    td["action"][3] = torch.ones(2, dtype=dtype)
    with pytest.raises(DemonstrationError) as err:
        validate(td, action_spec=OneHot(2, dtype=dtype))
    assert str(err.value) == "'action' is not one-hot at row 3"


def test_one_hot_action_all_zero_shows_row():
    td = _one_hot_pool(torch.bool)
    td["action"][8] = False
    with pytest.raises(DemonstrationError, match=r"'action' is not one-hot at row 8$"):
        validate(td, action_spec=OneHot(2))


@pytest.mark.parametrize(
    "dtype,row_value",
    [(torch.float32, [0.5, 0.5]), (torch.float32, [1.5, -0.5]), (torch.long, [2, -1])],
    ids=["float-0.5,0.5", "float-1.5,-0.5", "long-2,-1"],
)
def test_one_hot_action_entries_outside_0_1_shows_row(dtype, row_value):
    """A row whose entries are not all in {0, 1} is not one-hot, even if they sum to 1.

    BUG (demonstrations.py, ``_check_against_spec``): the check is only
    ``value.long().sum(-1) != 1``, so [2, -1] and [1.5, -0.5] (``long()`` -> [1, 0]) pass;
    [0.5, 0.5] is caught only because ``long()`` truncates it to [0, 0]."""
    td = _one_hot_pool(dtype)
    td["action"][4] = torch.tensor(row_value, dtype=dtype)
    with pytest.raises(DemonstrationError, match=r"'action' is not one-hot at row 4$"):
        validate(td, action_spec=OneHot(2, dtype=dtype))


def test_bounded_action_out_of_bounds_shows_row():
    td = make_pool()
    n = td.batch_size[0]
    spec = Bounded(low=-1.0, high=1.0, shape=(2,), dtype=torch.float32)
    action = torch.zeros(n, 2)
    action[6, 1] = 1.5
    td.set("action", action)
    validate(td.clone().set("action", torch.full((n, 2), 1.0)), action_spec=spec)  # bounds are inclusive
    with pytest.raises(DemonstrationError) as err:
        validate(td, action_spec=spec)
    assert str(err.value).startswith("'action' at row 6 is outside the spec bounds [[-1.0, -1.0], [1.0, 1.0]]")


def test_done_not_terminated_or_truncated_shows_row():
    td = make_pool()
    td["next", "done"][3] = True  # row 3 starts trajectory 1 (rows 3, 4): neither flag set
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == "'next.done' != terminated | truncated at row 3"


def test_done_missing_where_terminated_shows_row():
    td = make_pool()
    td["next", "done"][2] = False  # row 2 ends trajectory 0 with terminated=True
    with pytest.raises(DemonstrationError, match=r"'next.done' != terminated \| truncated at row 2$"):
        validate(td)


def test_traj_id_not_contiguous_shows_row():
    td = make_pool((3, 2, 4))
    # ids 0 0 0 1 1 2 2 2 2  ->  0 0 0 1 1 0 0 0 0 (trajectory 0 reappears at row 5)
    td["traj_id"][5:] = 0
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == "'traj_id' 0 reappears at row 5: its rows are not contiguous"


def test_step_gap_inside_trajectory_shows_row():
    td = make_pool((3, 2, 4))
    td["step"][7:] += 1  # trajectory 2 (rows 5..8): steps 0 1 3 4
    with pytest.raises(DemonstrationError) as err:
        validate(td)
    assert str(err.value) == "'step' jumps from 1 to 3 at row 7 inside traj_id 2 (a gap)"


def test_step_repeated_inside_trajectory_shows_row():
    td = make_pool((3, 2, 4))
    td["step"][1] = 0  # steps 0 0 2 in trajectory 0
    with pytest.raises(DemonstrationError, match=r"'step' jumps from 0 to 0 at row 1 inside traj_id 0"):
        validate(td)


def test_float_traj_id_rejected():
    td = make_pool()
    td.set("traj_id", td["traj_id"].float())
    with pytest.raises(DemonstrationError, match="'traj_id' and 'step' must be integer"):
        validate(td)


# ------------------------------------------------------------------ I/O
def test_memmap_round_trip(tmp_path):
    td = make_pool((5, 4, 6))
    path = save_demonstrations(td, tmp_path / "pool", observation_spec=OBS_SPEC, action_spec=ACT_SPEC)
    assert path == tmp_path / "pool" and (path / "meta.json").exists()
    loaded = load_demonstrations(path, observation_spec=OBS_SPEC, action_spec=ACT_SPEC)
    assert loaded.batch_size == td.batch_size
    assert set(loaded.keys(True, True)) == set(td.keys(True, True))
    assert (loaded == td).all()
    for key in td.keys(True, True):
        assert loaded.get(key).dtype == td.get(key).dtype, key


def test_save_validates_first(tmp_path):
    td = make_pool()
    td["action"][0] = 7
    with pytest.raises(DemonstrationError, match="row 0"):
        save_demonstrations(td, tmp_path / "pool", action_spec=ACT_SPEC)
    assert not (tmp_path / "pool").exists()


def test_load_missing_path_and_bad_suffix(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_demonstrations(tmp_path / "nothing")
    (tmp_path / "pool.csv").write_text("x")
    with pytest.raises(DemonstrationError, match="memmap directory or an .npz"):
        load_demonstrations(tmp_path / "pool.csv")


def _npz_arrays(td):
    inverse = {v: k for k, v in NPZ_KEYS.items()}
    return {inverse[k]: td.get(k).numpy() for k in td.keys(True, True)}


def test_npz_with_all_keys(tmp_path):
    td = make_pool((4, 3))
    np.savez(tmp_path / "pool.npz", **_npz_arrays(td))
    loaded = load_demonstrations(tmp_path / "pool.npz", observation_spec=OBS_SPEC, action_spec=ACT_SPEC)
    assert (loaded == td).all()


def test_npz_optional_keys_derived_and_flat_flags(tmp_path):
    td = make_pool((4, 3, 2), first_id=10)
    arrays = _npz_arrays(td)
    del arrays["done"], arrays["step"]
    for k in ("reward", "terminated", "truncated"):  # 1-D columns are accepted as [N]
        arrays[k] = arrays[k].reshape(-1)
    arrays["traj_id"] = arrays["traj_id"].astype(np.int32)
    np.savez(tmp_path / "pool.npz", **arrays)
    loaded = load_demonstrations(tmp_path / "pool.npz", observation_spec=OBS_SPEC, action_spec=ACT_SPEC)
    assert loaded["step"].tolist() == [0, 1, 2, 3, 0, 1, 2, 0, 1]
    assert loaded["traj_id"].dtype == torch.long
    assert loaded["traj_id"].tolist() == [10] * 4 + [11] * 3 + [12] * 2
    assert loaded["next", "done"].shape == (9, 1) and loaded["next", "done"].dtype == torch.bool
    assert loaded["next", "done"].reshape(-1).nonzero().reshape(-1).tolist() == [3, 6, 8]
    assert loaded["next", "reward"].shape == (9, 1)
    assert (loaded == td).all()


@pytest.mark.parametrize("drop", ["next_observation", "reward", "traj_id"])
def test_npz_missing_key(tmp_path, drop):
    arrays = _npz_arrays(make_pool())
    del arrays[drop]
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match=re.escape(f"missing the keys ['{drop}']")):
        load_demonstrations(tmp_path / "pool.npz")


def test_npz_row_count_mismatch(tmp_path):
    arrays = _npz_arrays(make_pool())
    arrays["reward"] = arrays["reward"][:-1]
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match="'reward' has 8 rows, 'observation' has 9"):
        load_demonstrations(tmp_path / "pool.npz")


def test_npz_validation_reports_row(tmp_path):
    arrays = _npz_arrays(make_pool())
    arrays["action"][3] = 5
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match="'action' at row 3 is 5"):
        load_demonstrations(tmp_path / "pool.npz", action_spec=ACT_SPEC)


# ------------------------------------------------------------------ trajectories
def _big_pool(num=20):
    lengths = [2 + (i * 7) % 5 for i in range(num)]
    return make_pool(tuple(lengths), first_id=100), lengths


def test_trajectory_ids_in_order_of_appearance():
    td = make_pool((2, 2, 2))
    td["traj_id"] = torch.tensor([7, 7, 3, 3, 5, 5])
    assert trajectory_ids(td).tolist() == [7, 3, 5]


def test_sample_trajectories_deterministic_distinct_and_whole():
    pool, lengths = _big_pool()
    length_of = {100 + i: t for i, t in enumerate(lengths)}
    draw = sample_trajectories(pool, 5, seed=3)
    again = sample_trajectories(pool, 5, seed=3)
    assert (draw == again).all()
    ids = trajectory_ids(draw).tolist()
    assert len(ids) == 5 and len(set(ids)) == 5
    # whole trajectories, in their original order
    assert draw.batch_size[0] == sum(length_of[i] for i in ids)
    assert ids == sorted(ids)
    validate(draw)
    for i in ids:
        rows = draw[draw["traj_id"] == i]
        assert rows["step"].tolist() == list(range(length_of[i]))
        assert (rows == pool[pool["traj_id"] == i]).all()


def test_sample_trajectories_seeds_differ():
    pool, _ = _big_pool()
    draws = {tuple(trajectory_ids(sample_trajectories(pool, 3, seed=s)).tolist()) for s in range(6)}
    assert len(draws) >= 5  # C(20, 3) = 1140 possible draws
    one = {int(trajectory_ids(sample_trajectories(pool, 1, seed=s))[0]) for s in range(10)}
    assert len(one) >= 5


def test_sample_all_trajectories_is_the_pool():
    pool, _ = _big_pool()
    assert (sample_trajectories(pool, 20, seed=0) == pool).all()


@pytest.mark.parametrize("k", [0, 21])
def test_sample_trajectories_bad_count(k):
    pool, _ = _big_pool()
    with pytest.raises(DemonstrationError, match=f"cannot draw {k} trajectories from a pool of 20"):
        sample_trajectories(pool, k, seed=0)


def test_concat_rollouts_layout():
    a = make_pool((3,)).exclude("traj_id", "step")
    b = make_pool((2,), seed=1).exclude("traj_id", "step")
    td = concat_rollouts([a, b], start_traj_id=4)
    assert td["traj_id"].tolist() == [4, 4, 4, 5, 5]
    assert td["step"].tolist() == [0, 1, 2, 0, 1]
    assert "traj_id" not in a.keys()
    validate(td)


# ------------------------------------------------------------------ the committed pool
def test_cartpole_pool_matches_env_specs_and_expert_returns():
    from torchrl_qvirl.envs.classic_control import make_classic_env

    env = make_classic_env("CartPole-v1")
    try:
        pool = load_demonstrations(
            ROOT / "demos" / "CartPole-v1",
            observation_spec=env.observation_spec["observation"],
            action_spec=env.action_spec,
        )
    finally:
        env.close()
    ids = trajectory_ids(pool)
    assert ids.numel() == 100
    traj = pool["traj_id"].reshape(-1)
    index = torch.searchsorted(ids.sort().values, traj)
    returns = torch.zeros(ids.numel(), dtype=torch.float64).index_add_(
        0, index, pool["next", "reward"].reshape(-1).double()
    )
    assert returns.tolist() == [500.0] * 100
    # each episode ends exactly once, on its last row (CartPole's 500-step time limit)
    done = pool["next", "done"].reshape(-1)
    assert int(done.sum()) == 100
    last = torch.ones_like(done)
    last[:-1] = traj[1:] != traj[:-1]
    assert (done == last).all()
    assert bool(pool["next", "truncated"].reshape(-1)[last].all())


# ------------------------------------------------------------------ damaged files and read-only pools
def _saved(tmp_path, lengths=(5, 4, 6)):
    td = make_pool(lengths)
    return td, save_demonstrations(td, tmp_path / "pool", observation_spec=OBS_SPEC, action_spec=ACT_SPEC)


@pytest.mark.parametrize("file, new_size", [
    ("observation.memmap", "half"), ("observation.memmap", "odd"), ("action.memmap", 0),
    ("next/observation.memmap", "half"), ("next/done.memmap", 0),
])
def test_damaged_memmap_file_is_refused_naming_file_and_sizes(tmp_path, file, new_size):
    _, path = _saved(tmp_path)
    target = path / file
    full = target.stat().st_size
    size = {"half": full // 2, "odd": full - 3}.get(new_size, new_size)
    with open(target, "r+b") as f:
        f.truncate(size)
    with pytest.raises(DemonstrationError, match=rf"{re.escape(file)}: {size} bytes, expected {full}"):
        load_demonstrations(path)
    assert target.stat().st_size == size  # the failed load did not grow the file back


def test_missing_memmap_file_and_broken_meta_name_the_path(tmp_path):
    _, path = _saved(tmp_path)
    (path / "step.memmap").unlink()
    with pytest.raises(DemonstrationError, match=r"step\.memmap: missing"):
        load_demonstrations(path)
    _, path = _saved(tmp_path / "b")
    meta = path / "next" / "meta.json"
    meta.write_text(meta.read_text()[: len(meta.read_text()) // 2])
    with pytest.raises(DemonstrationError, match=r"next/meta\.json: unreadable memmap metadata"):
        load_demonstrations(path)


def test_in_place_ops_on_a_loaded_pool_never_write_the_files(tmp_path):
    td, path = _saved(tmp_path)
    before = {p: p.read_bytes() for p in path.rglob("*.memmap")}
    loaded = load_demonstrations(path)
    loaded["observation"].mul_(0)
    loaded["next", "reward"].add_(5)
    assert {p: p.read_bytes() for p in path.rglob("*.memmap")} == before
    assert (load_demonstrations(path) == td).all()


@pytest.mark.parametrize("damage", ["truncated", "empty"])
def test_damaged_npz_names_the_path(tmp_path, damage):
    td = make_pool((4, 3))
    path = tmp_path / "pool.npz"
    np.savez(path, **_npz_arrays(td))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"")
    with pytest.raises(DemonstrationError, match=rf"{re.escape(str(path))}: not a readable \.npz"):
        load_demonstrations(path)


def test_npz_fractional_traj_ids_are_refused_not_merged(tmp_path):
    td = make_pool((4, 3))
    arrays = _npz_arrays(td)
    arrays["traj_id"] = np.array([0.2] * 4 + [0.8] * 3)  # int() would make all seven rows trajectory 0
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match="'traj_id' must be integer-valued, row 0 is 0.2"):
        load_demonstrations(tmp_path / "pool.npz")
    arrays["traj_id"] = np.array([0.0] * 4 + [1.0] * 3)  # integer-valued floats are fine
    np.savez(tmp_path / "ok.npz", **arrays)
    assert load_demonstrations(tmp_path / "ok.npz")["traj_id"].dtype == torch.int64


def test_trajectory_must_end_with_done_and_only_there():
    td = make_pool((3, 2, 4))
    cut = td.clone()
    cut["next", "terminated"][2] = False
    cut["next", "done"][2] = False
    with pytest.raises(DemonstrationError, match="traj_id 0 ends at row 2 without 'next.done'"):
        validate(cut)
    merged = td.clone()
    merged["next", "truncated"][6] = True
    merged["next", "done"][6] = True
    with pytest.raises(DemonstrationError, match="'next.done' at row 6 is not the last row of traj_id 2"):
        validate(merged)


def test_transitions_to_pool_keeps_complete_trajectories_in_order():
    import pytest as _pytest
    from tensordict import TensorDict as _TD

    from torchrl_qvirl.data import DemonstrationError, transitions_to_pool

    n = 7
    done = torch.tensor([0, 0, 1, 0, 1, 0, 0], dtype=torch.bool)[:, None]  # the last trajectory is cut
    td = _TD(observation=torch.arange(n, dtype=torch.float32)[:, None], action=torch.zeros(n, 1),
             collector=_TD(traj_ids=torch.tensor([4, 4, 4, 5, 5, 6, 6]), batch_size=[n]),
             next=_TD(observation=torch.arange(1, n + 1, dtype=torch.float32)[:, None], reward=torch.ones(n, 1),
                      terminated=done.clone(), truncated=torch.zeros(n, 1, dtype=torch.bool), done=done, batch_size=[n]),
             batch_size=[n])
    pool = transitions_to_pool(td)
    assert pool["traj_id"].tolist() == [0, 0, 0, 1, 1] and pool["step"].tolist() == [0, 1, 2, 0, 1]
    assert pool["observation"].squeeze(-1).tolist() == [0, 1, 2, 3, 4]
    with _pytest.raises(DemonstrationError, match="no complete trajectory"):
        transitions_to_pool(td[5:])
    with _pytest.raises(DemonstrationError, match="no \\('collector', 'traj_ids'\\) entry"):
        transitions_to_pool(td.exclude(("collector", "traj_ids")))


def test_transitions_to_pool_splits_a_resumed_collectors_reused_ids():
    """A collector restarted from a checkpoint numbers its trajectories from 0 again: the same id names a
    trajectory of each process. Both complete ones are kept; the piece cut by the end of the first process
    is dropped (its observations do not chain into the second process's)."""
    from tensordict import TensorDict as _TD

    from torchrl_qvirl.data import transitions_to_pool

    # process 1: traj 0 = rows 0-2 (done), traj 1 = rows 3-4 (cut); process 2: traj 0 = rows 5-6 (done), traj 1 = 7-9
    ids = torch.tensor([0, 0, 0, 1, 1, 0, 0, 1, 1, 1])
    done = torch.tensor([0, 0, 1, 0, 0, 0, 1, 0, 0, 1], dtype=torch.bool)[:, None]
    obs = torch.tensor([0., 1, 2, 10, 11, 20, 21, 30, 31, 32])[:, None]
    nxt = obs + 1
    n = ids.numel()
    td = _TD(observation=obs, action=torch.arange(n, dtype=torch.float32)[:, None], collector=_TD(traj_ids=ids, batch_size=[n]),
             next=_TD(observation=nxt, reward=torch.ones(n, 1), terminated=done.clone(),
                      truncated=torch.zeros(n, 1, dtype=torch.bool), done=done, batch_size=[n]), batch_size=[n])
    pool = transitions_to_pool(td)
    assert pool["action"].squeeze(-1).tolist() == [0, 1, 2, 5, 6, 7, 8, 9]  # rows 3-4 (cut) dropped, nothing else
    assert pool["traj_id"].tolist() == [0, 0, 0, 1, 1, 2, 2, 2]
    assert pool["step"].tolist() == [0, 1, 2, 0, 1, 0, 1, 2]
    # interleaved envs (a batch flattened env-major) keep each id's rows in storage order
    inter = td[torch.tensor([0, 3, 1, 4, 2])]
    inter["next", "done"][3] = True  # traj 1 now ends at its second row
    pool = transitions_to_pool(inter)
    assert pool["action"].squeeze(-1).tolist() == [0, 1, 2, 3, 4] and pool["traj_id"].tolist() == [0, 0, 0, 1, 1]


# ------------------------------------------------------------------ digests, chaining, refused targets
def _flip(path: Path, offset: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_a_pool_is_refused_naming_the_file(tmp_path):
    """Sizes are unchanged, values stay finite: only the digest written with the pool tells."""
    td, path = _saved(tmp_path)
    target = path / "next" / "reward.memmap"
    _flip(target, 4 * 2 + 3)  # row 2's float32 exponent byte: a finite, wrong reward
    with pytest.raises(DemonstrationError, match=rf"{re.escape(str(target))}: SHA-256 differs"):
        load_demonstrations(path)
    # the rule for pools written before digests existed: no digests.json, loaded with the size checks only
    (path / "digests.json").unlink()
    loaded = load_demonstrations(path)
    assert loaded["next", "reward"][2] != td["next", "reward"][2]


def test_committed_pools_carry_digests_and_load():
    pools = [p for p in sorted((ROOT / "demos").iterdir()) if p.is_dir()]
    pools += sorted((ROOT / "datasets").glob("*-snapshot/replay"))
    assert len(pools) >= 15
    for pool in pools:
        assert (pool / "digests.json").exists(), pool
        assert load_demonstrations(pool).batch_size[0] > 0


def test_rows_that_do_not_chain_are_refused_naming_the_pool_and_row(tmp_path):
    td = make_pool((5, 4, 6))
    broken = td.clone()
    broken["next", "observation"][6] += 1.0  # inside traj 1 (rows 5..8)
    path = save_demonstrations(broken, tmp_path / "broken")
    with pytest.raises(DemonstrationError, match=rf"{re.escape(str(path))}: row 6's 'next.observation' is not "
                                                 r"row 7's 'observation' inside traj_id 1"):
        load_demonstrations(path)
    assert load_demonstrations(path, chained=False).batch_size[0] == 15
    swapped = td.clone()
    rows = torch.arange(15)
    rows[[1, 2]] = rows[[2, 1]]  # rows 1 and 2 swapped in time, 'step' left in order
    for key in ("observation", "action", ("next", "observation"), ("next", "reward")):
        swapped.set(key, td.get(key)[rows])
    np.savez(tmp_path / "swapped.npz", **_npz_arrays(swapped))
    with pytest.raises(DemonstrationError, match=r"swapped\.npz: row 0's 'next.observation' is not row 1's"):
        load_demonstrations(tmp_path / "swapped.npz")


def test_npz_zero_d_array_is_named(tmp_path):
    arrays = _npz_arrays(make_pool())
    arrays["observation"] = np.array(1.0)
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match=r"pool\.npz: \['observation'\] are 0-d arrays"):
        load_demonstrations(tmp_path / "pool.npz")


def test_npz_float_terminated_is_named_not_a_done_position(tmp_path):
    arrays = _npz_arrays(make_pool((4, 3)))
    del arrays["done"]
    arrays["terminated"] = np.where(arrays["terminated"], 1.0, 0.99)  # a discount, not a flag
    np.savez(tmp_path / "pool.npz", **arrays)
    with pytest.raises(DemonstrationError, match=r"pool\.npz: 'terminated' must be boolean \(or 0/1\), row 0 is 0\.99"):
        load_demonstrations(tmp_path / "pool.npz")


def test_edited_meta_json_shape_names_the_file(tmp_path):
    import json

    _, path = _saved(tmp_path)
    (path / "digests.json").unlink(missing_ok=True)  # caught even without digests
    meta = json.loads((path / "meta.json").read_text())
    meta["shape"] = [14]
    (path / "meta.json").write_text(json.dumps(meta))
    meta_json = re.escape(str(path / "meta.json"))
    with pytest.raises(DemonstrationError, match=rf"{meta_json}: '\w+' has shape \[15(, 3)?\], "
                                                 r"which does not start with the batch shape \[14\]"):
        load_demonstrations(path)


def test_save_refuses_a_target_that_is_not_a_pool(tmp_path):
    td = make_pool()
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "thesis.tex").write_text("mine")
    with pytest.raises(FileExistsError, match=r"mine: holds files that are not a demonstrations"):
        save_demonstrations(td, folder)
    assert (folder / "thesis.tex").read_text() == "mine"
    plain = tmp_path / "notes.txt"
    plain.write_text("mine")
    with pytest.raises(FileExistsError, match=r"notes\.txt: a file is there"):
        save_demonstrations(td, plain)
    assert plain.read_text() == "mine"
    save_demonstrations(td, folder, overwrite=True)
    assert not (folder / "thesis.tex").exists() and (load_demonstrations(folder) == td).all()
    other = make_pool(seed=1)
    save_demonstrations(other, folder)  # a pool of ours: replaced
    (folder / "digests.json").unlink()  # written before digests: recognised by its meta.json
    save_demonstrations(td, folder)
    assert (load_demonstrations(folder) == td).all()


def test_saved_pool_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        _, path = _saved(tmp_path)
    finally:
        os.umask(old)
    assert {p.stat().st_mode & 0o777 for p in path.rglob("*") if p.is_file()} == {0o644}
    assert {p.stat().st_mode & 0o777 for p in [path, *path.rglob("*")] if p.is_dir()} == {0o755}
