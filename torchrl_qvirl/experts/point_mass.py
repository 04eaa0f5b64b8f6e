"""The scripted expert of :class:`~torchrl_qvirl.envs.PointMassHazardEnv`: the hazard gridworld's optimal
cell path, followed in continuous space."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_qvirl.envs.gridworld import ACTION_DELTAS
from torchrl_qvirl.envs.hazard_gridworld import hazard_gridworld
from torchrl_qvirl.envs.point_mass_hazard import cell_centre, cell_of

__all__ = ["PointMassHazardExpert"]


class PointMassHazardExpert(TensorDictModuleBase):
    """Acts toward the centre of the next cell on the hazard gridworld's optimal path: in the cell ``(row, col)``
    holding the point, the greedy action of the true optimal Q (``hazard_gridworld(...).mdp.optimal_q()``) names
    the next cell; the action is ``(centre − position) / step_size``, clipped to ``[−1, 1]`` per coordinate.
    With the true reward the path goes around the hazard from every cell outside it. Stateless and batched:
    ``observation [*B, 2]`` → ``action [*B, 2]``.

    Args:
        step_size (float): the env's ``step_size`` (default one cell, 1/7).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.envs import simulate_point_mass
        >>> from torchrl_qvirl.experts import PointMassHazardExpert
        >>> expert = PointMassHazardExpert()
        >>> expert(TensorDict(observation=torch.tensor([[0.5 / 7, 0.5 / 7]]), batch_size=[1]))["action"].round().tolist()
        [[1.0, 0.0]]
        >>> out = simulate_point_mass(expert, torch.tensor([[0.5 / 7, 3.5 / 7]]).expand(20, 2),  # from the test start (3, 0)
        ...                           generator=torch.Generator().manual_seed(0))
        >>> bool(out["reached_goal"].all()), bool(out["hazard_visit"].any())  # (0, 0) moves right; (3, 0) goes around
        (True, False)
    """

    def __init__(self, step_size: float = 1.0 / 7):
        super().__init__()
        exp = hazard_gridworld(seed=0)
        size = exp.grid_size
        greedy = exp.mdp.optimal_q().argmax(-1)
        targets = []
        for s in range(size * size):
            row, col = divmod(s, size)
            d_row, d_col = ACTION_DELTAS[int(greedy[s])]
            nrow, ncol = min(max(row + d_row, 0), size - 1), min(max(col + d_col, 0), size - 1)
            targets.append(cell_centre(nrow, ncol, size))
        self.register_buffer("targets", torch.stack(targets))  # [S, 2] the next cell's centre from each cell
        self.grid_size, self.step_size = size, float(step_size)
        self.in_keys, self.out_keys = ["observation"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position = tensordict.get("observation")
        cell = cell_of(position, self.grid_size)
        target = self.targets[cell[..., 0] * self.grid_size + cell[..., 1]].to(position)
        tensordict.set("action", ((target - position) / self.step_size).clamp(-1.0, 1.0))
        return tensordict
