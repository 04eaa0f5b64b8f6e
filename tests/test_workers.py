"""map_in_processes (jobs in spawned worker processes) and evaluate_methods over workers."""
import operator
from functools import partial

import pytest
import torch

from torchrl_qvirl.envs.safety import make_safety_env
from torchrl_qvirl.modules.baselines import make_continuous_bc_actor
from torchrl_qvirl.record import ScalarRecorder, evaluate_methods
from torchrl_qvirl.record.evaluate import _episode_chunks
from torchrl_qvirl.trainers.workers import map_in_processes


def test_map_in_processes_keeps_the_order_and_the_values():
    jobs = [(torch.arange(4.0) + i, torch.full((4,), 2.0)) for i in range(5)]
    seen = []
    out = map_in_processes(torch.pow, jobs, workers=2, on_result=lambda i, r: seen.append(i))
    assert sorted(seen) == list(range(5))
    for (base, exp), result in zip(jobs, out):
        assert torch.equal(result, base ** exp)
    assert [torch.equal(a, b) for a, b in zip(out, map_in_processes(torch.pow, jobs, workers=1))] == [True] * 5


def test_map_in_processes_names_the_failed_job_and_rejects_bad_counts():
    with pytest.raises(RuntimeError, match=r"job 1 of 2 \(truediv\) failed in its worker process: ZeroDivisionError"):
        map_in_processes(operator.truediv, [(1, 1), (1, 0)], workers=2)
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        map_in_processes(operator.add, [(1, 2)], workers=0)
    with pytest.raises(ValueError, match="threads must be >= 1, got 0"):
        map_in_processes(operator.add, [(1, 2)], threads=0)


def test_episode_chunks_cover_every_episode_once():
    assert _episode_chunks(20, 2) == [(0, 10), (10, 10)]
    assert _episode_chunks(5, 3) == [(0, 2), (2, 1), (3, 2)]
    assert _episode_chunks(2, 4) == [(0, 1), (1, 1)]  # never an empty chunk
    assert sum(n for _, n in _episode_chunks(7, 3)) == 7


def test_evaluate_methods_in_workers_plays_the_sequential_episodes():
    """Two policies, 3 seeded episodes each, split over 2 worker processes: every episode's reward and
    cost equal the sequential loop's, in seed order."""
    make_env = partial(make_safety_env, "SafetyPointGoal1-v0")
    spec = make_env().action_spec
    torch.manual_seed(0)
    policies = {name: make_continuous_bc_actor(60, spec, num_cells=(16,)) for name in ("a", "b")}
    kwargs = dict(seed=7, max_steps=25)
    alone = evaluate_methods(make_env, policies, 3, workers=1, **kwargs)
    split = evaluate_methods(make_env, policies, 3, workers=2, **kwargs)
    assert alone.keys() == split.keys() == {"a", "b"}
    for name in policies:
        for key in ("episode_reward", "episode_cost", "episode_lengths", "mean_reward", "sem_reward", "mean_cost"):
            assert split[name][key] == alone[name][key], (name, key)
    assert alone["a"]["episode_reward"] != alone["b"]["episode_reward"]  # two different policies


def test_scalar_recorder_replays_into_a_logger():
    recorder = ScalarRecorder()
    recorder.log_scalar("train/loss", torch.tensor(1.5), step=3)
    recorder.log_scalar("eval/r", 2, step=None)
    target = ScalarRecorder()
    recorder.replay(target)
    assert target.scalars == [("train/loss", 1.5, 3), ("eval/r", 2.0, None)]
    recorder.replay(None)  # no logger: nothing to do
