"""TrainingLoop: the library's loop as an iterable, written out in a recipe, is run_loop's loop: the same
history, the same parameters, the same resume; misuse and diverging steps are named."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl.functional.checks import NonFiniteValueError
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.loop import TrainingDivergedError, TrainingLoop, run_loop
from torchrl_qvirl.trainers.update import make_update


class _Regression(torch.nn.Module):
    """A linear model's squared error on noisy batches (a random batch per step: RNG-dependent)."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(3, 1)

    def forward(self, batch):
        err = self.net(batch["x"]).squeeze(-1) - batch["y"]
        return TensorDict({"loss_mse": (err ** 2).mean(), "abs_error": err.abs().mean().detach()})


def _sample():
    x = torch.randn(16, 3)
    return TensorDict({"x": x, "y": x.sum(-1) + 0.1 * torch.randn(16)}, batch_size=[16])


def _setup(seed=0):
    torch.manual_seed(seed)
    loss = _Regression()
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    return loss, optimizer, make_update(loss, optimizer)


def _written_out(iterations, checkpoint=None, collect_every=5, stop_after=None):
    loss, optimizer, update = _setup()
    collected = []
    with TrainingLoop(iterations, stateful={"loss": loss, "optimizer": optimizer}, checkpoint=checkpoint,
                      resume_collect=lambda frames: None, progress=False, log_every=7) as loop:
        for step in loop:
            if step % collect_every == 0:
                collected.append(step)
                loop.frames += 3
            loop.record(*update(_sample()))
            if stop_after is not None and step + 1 == stop_after:
                raise KeyboardInterrupt  # an interruption right after a step (the checkpoint is older)
    return loss, loop.result(), collected


def test_the_written_out_loop_is_run_loop():
    loss_a, stats_a, collected = _written_out(30)
    loss_b, optimizer, update = _setup()
    stats_b = run_loop(update, _sample, 30, stateful={"loss": loss_b, "optimizer": optimizer}, collect=lambda: 3,
                       collect_every=5, progress=False, log_every=7)
    assert collected == [0, 5, 10, 15, 20, 25] and stats_a["online_frames"] == stats_b["online_frames"] == 18
    assert stats_a["history"] == stats_b["history"]
    assert [row["iteration"] for row in stats_a["history"]] == [0, 7, 14, 21, 28, 29]
    assert all("online_frames" in row and "abs_error" in row for row in stats_a["history"])
    for a, b in zip(loss_a.parameters(), loss_b.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_an_interrupted_written_out_loop_resumes_bit_identically(tmp_path):
    loss_ref, stats_ref, _ = _written_out(30)
    with pytest.raises(KeyboardInterrupt):
        _written_out(30, checkpoint=Checkpointer(tmp_path, every=10), stop_after=17)
    loss, stats, collected = _written_out(30, checkpoint=Checkpointer(tmp_path, every=10))
    assert stats["resumed_from"] == 10 and collected == [10, 15, 20, 25] and stats["online_frames"] == 18
    assert stats["history"] == stats_ref["history"]
    for a, b in zip(loss.parameters(), loss_ref.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_step_without_record_is_refused():
    loss, optimizer, update = _setup()
    with pytest.raises(RuntimeError, match="step 0 ended without loop.record"):
        with TrainingLoop(5, stateful={"loss": loss}, progress=False) as loop:
            for _ in loop:
                update(_sample())


def test_iterating_outside_the_context_is_refused_and_a_loop_runs_once():
    loop = TrainingLoop(3, stateful={}, progress=False)
    with pytest.raises(RuntimeError, match="inside its context"):
        next(iter(loop))
    with pytest.raises(RuntimeError, match="after the `with TrainingLoop"):
        loop.result()
    loss, optimizer, update = _setup()
    with TrainingLoop(2, stateful={"loss": loss}, progress=False) as loop:
        for _ in loop:
            loop.record(*update(_sample()))
    with pytest.raises(RuntimeError, match="runs once"):
        with loop:
            pass


def test_a_non_finite_loss_term_names_the_step_and_the_term():
    loss, optimizer, update = _setup()
    with pytest.raises(TrainingDivergedError, match="at iteration 3 of 10: the loss term loss_mse is nan") as info:
        with TrainingLoop(10, stateful={"loss": loss, "optimizer": optimizer}, progress=False) as loop:
            for step in loop:
                out, extra = update(_sample())
                if step == 3:
                    out["loss_mse"] = torch.tensor(float("nan"))
                loop.record(out, extra)
    assert info.value.iteration == 3 and info.value.term == "loss_mse" and info.value.lrs == [1e-2]


def test_a_step_refused_for_non_finite_values_is_a_divergence():
    loss, optimizer, update = _setup()
    with pytest.raises(TrainingDivergedError, match="at iteration 2 of 10: .*the step raised NonFiniteValueError"):
        with TrainingLoop(10, stateful={"loss": loss, "optimizer": optimizer}, progress=False) as loop:
            for step in loop:
                if step == 2:
                    raise NonFiniteValueError("scale has NaN")
                loop.record(*update(_sample()))
    # any other error of the body passes through unchanged while the parameters are finite
    with pytest.raises(ValueError, match="^a bad batch$"):
        with TrainingLoop(10, stateful={"loss": loss}, progress=False) as loop:
            for step in loop:
                raise ValueError("a bad batch")


def test_stop_ends_early_with_a_checkpoint_and_evaluate_keeps_the_rng(tmp_path):
    loss, optimizer, update = _setup()
    seen = []
    with TrainingLoop(50, stateful={"loss": loss, "optimizer": optimizer}, checkpoint=Checkpointer(tmp_path, every=100),
                      progress=False, stop=lambda: len(seen) == 2,
                      evaluate=lambda step: seen.append(step) or {"draw": torch.rand(()).item()}, evaluate_every=4) as loop:
        for step in loop:
            loop.record(*update(_sample()))
    stats = loop.result()
    assert stats["stopped_at"] == 8 and [row["iteration"] for row in stats["evaluations"]] == [4, 8]
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["iteration"] == 50  # done: not resumed again
    # the evaluations drew from the RNG and restored it: the training equals 8 steps without evaluations
    loss_b, optimizer_b, update_b = _setup()
    with TrainingLoop(8, stateful={"loss": loss_b, "optimizer": optimizer_b}, progress=False) as loop_b:
        for step in loop_b:
            loop_b.record(*update_b(_sample()))
    for a, b in zip(loss.parameters(), loss_b.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        TrainingLoop(0, stateful={})
    with pytest.raises(ValueError, match="log_every must be >= 1"):
        TrainingLoop(3, stateful={}, log_every=0)
    with pytest.raises(ValueError, match="evaluate needs evaluate_every >= 1"):
        TrainingLoop(3, stateful={}, evaluate=lambda step: {})
