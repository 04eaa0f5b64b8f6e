"""Training length chosen on held-out demonstrations (HeldOutSelection through train_offline): the kept members
are those of the best held-out score, the score curve is the loop's evaluations, and both survive a resume."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_qvirl.trainers import HeldOutSelection
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.offline import OfflineConfig, apprentice_actor, train_offline


def _demos(seed: int, n: int = 64, flip: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    action = (obs[:, 0] > 0).long()
    if flip:  # held-out rows that disagree with the training rule: the more BC learns, the worse it scores
        action = 1 - action
    done = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(observation=obs, action=action, traj_id=torch.zeros(n, dtype=torch.long),
                      next=TensorDict(observation=torch.randn(n, 4, generator=g), terminated=done, done=done,
                                      batch_size=[n]), batch_size=[n])


def _accuracy(member, demos) -> float:
    taken = apprentice_actor("bc", member)(demos.select("observation").clone()).get("action")
    return float((taken == demos.get("action")).float().mean())


@pytest.mark.parametrize("members", [1, 2])
def test_the_kept_members_are_those_of_the_best_held_out_score(members):
    cfg = OfflineConfig(iterations=300, batch_size=32, lr=1e-2, num_cells=(16,))
    train = [_demos(k) for k in range(members)]
    held_out = [_demos(100 + k, flip=True) for k in range(members)]
    trained, stats = train_offline("bc", train, 4, 2, cfg, seed=0, progress=False, held_out=held_out, held_out_every=50)
    result = stats["held_out"]
    assert [step for step, _ in result["curve"]] == [50, 100, 150, 200, 250, 300]
    for k in range(members):
        curve = [scores[k] for _, scores in result["curve"]]
        best = max(curve)
        assert result["best_accuracy"][k] == pytest.approx(best, abs=1e-6)
        assert result["best_step"][k] == result["curve"][curve.index(best)][0]  # the first best
        assert result["best_step"][k] < 300  # the flipped rule: the score falls as BC learns the training rule
        assert _accuracy(result["members"][k], held_out[k]) == pytest.approx(best, abs=1e-6)
        assert _accuracy(trained[k], held_out[k]) == pytest.approx(curve[-1], abs=1e-6)
        assert curve[-1] < best


def test_the_selection_resumes_from_a_checkpoint(tmp_path):
    cfg = OfflineConfig(iterations=200, batch_size=32, lr=1e-2, num_cells=(16,))
    train, held_out = [_demos(0), _demos(1)], [_demos(100, flip=True), _demos(101, flip=True)]
    run = lambda: train_offline("bc", train, 4, 2, cfg, seed=0, progress=False, held_out=held_out,  # noqa: E731
                                held_out_every=50, checkpoint=Checkpointer(tmp_path, every=100))
    _, first = run()
    _, again = run()  # the finished run is restored from its checkpoint, not trained again
    assert again["resumed_from"] == 200
    assert again["held_out"]["curve"] == first["held_out"]["curve"]
    assert again["held_out"]["best_step"] == first["held_out"]["best_step"]
    for a, b in zip(again["held_out"]["members"], first["held_out"]["members"]):
        torch.testing.assert_close(TensorDict.from_module(a), TensorDict.from_module(b))


def test_one_held_out_set_a_member():
    cfg = OfflineConfig(iterations=10, num_cells=(8,))
    with pytest.raises(ValueError, match="one set per member"):
        train_offline("bc", [_demos(0), _demos(1)], 4, 2, cfg, progress=False, held_out=[_demos(2)])
    from torchrl_qvirl.trainers.offline import make_offline_loss

    loss = make_offline_loss("bc", 4, 2, cfg, num_expert=8)
    with pytest.raises(ValueError, match="non-empty"):
        HeldOutSelection(loss, [_demos(0)[:0]], lambda m: m)
