"""SEABO's search-based reward (Lyu et al. 2024) as a TorchRL transform: the peer of
:class:`~torchrl_qvirl.envs.QVIRLReward` on the same offline data."""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from tensordict import TensorDictBase
from torchrl.envs import Transform

__all__ = ["SEABOReward"]


class SEABOReward(Transform):
    r"""``r(s, a, s') = α · exp(−β · d / |A|)``, d the Euclidean distance of concat(s, a, s') to its
    nearest neighbour among the demonstration's transitions (a k-d tree, k = 1; scipy's ``cKDTree``),
    ``|A|`` the action dimension; written into ``("next", out_key)`` ``[*B, 1]``.

    SEABO builds the tree on the raw (unnormalised) concatenation and does not rescale the reward; its
    per-task settings are α = 1, β = 0.5, except hopper-medium-replay (β = 1) and hopper-medium-expert
    (α = 10, β = 0.1).

    Works on stored transitions (:meth:`forward` on a ``[*B]`` TensorDict with ``("next", ...)``, as
    a replay-buffer transform or to relabel a dataset) and in an env (``_step``).

    Args:
        demonstrations: ``[N]`` transitions with ``observation``, ``action`` and ``("next", "observation")``.

    Keyword Args:
        alpha: α > 0 (scale).
        beta: β > 0 (inverse length scale, per action dimension).
        out_key: where the reward goes (under ``"next"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> demo = TensorDict(observation=torch.zeros(4, 3), action=torch.zeros(4, 2),
        ...                   next=TensorDict(observation=torch.zeros(4, 3), batch_size=[4]), batch_size=[4])
        >>> reward = SEABOReward(demo, alpha=1.0, beta=0.5)
        >>> td = demo[:2].clone()
        >>> reward(td)["next", "reward"].squeeze(-1)  # on the demonstration itself: d = 0
        tensor([1., 1.])
    """

    def __init__(self, demonstrations: TensorDictBase, *, alpha: float = 1.0, beta: float = 0.5,
                 out_key="reward"):
        for name, value in (("alpha", alpha), ("beta", beta)):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if demonstrations.batch_dims != 1 or demonstrations.batch_size[0] == 0:
            raise ValueError(f"demonstrations must be a non-empty [N] TensorDict, got {tuple(demonstrations.batch_size)}")
        super().__init__(in_keys=["observation", "action"], out_keys=[out_key])
        keys = self._keys(demonstrations)
        if not np.isfinite(keys).all():
            raise ValueError("the demonstrations hold NaN or inf: the k-d tree needs finite points")
        self.alpha, self.beta, self.out_key = float(alpha), float(beta), out_key
        self.action_dim = demonstrations["action"].shape[-1]
        self.tree = cKDTree(keys)

    @staticmethod
    def _keys(td: TensorDictBase) -> np.ndarray:
        """concat(s, a, s') of each transition, flattened over the batch: ``[prod(B), 2 obs + act]`` float64."""
        missing = [k for k in ("observation", "action", ("next", "observation")) if k not in td.keys(True)]
        if missing:
            raise KeyError(f"SEABOReward: the transitions lack {missing}")
        n = td.batch_size.numel()
        parts = [td.get(k).reshape(n, -1).double() for k in ("observation", "action", ("next", "observation"))]
        return torch.cat(parts, -1).numpy()

    def distance(self, td: TensorDictBase) -> torch.Tensor:
        """The nearest-neighbour distance d of each transition ``[*B]`` (float64)."""
        keys = self._keys(td)
        if keys.shape[1] != self.tree.m:
            raise ValueError(f"transitions of {keys.shape[1]} features (s, a, s') against a tree of {self.tree.m}")
        d, _ = self.tree.query(keys, k=1)
        return torch.from_numpy(np.asarray(d)).reshape(td.batch_size)

    def reward(self, td: TensorDictBase) -> torch.Tensor:
        """``α exp(−β d / |A|)`` ``[*B, 1]`` (float32)."""
        d = self.distance(td)
        return (self.alpha * torch.exp(-self.beta * d / self.action_dim)).to(torch.float32).unsqueeze(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Stored transitions ``[*B]`` with ``("next", "observation")``: writes ``("next", out_key)`` ``[*B, 1]``."""
        tensordict.get("next").set(self.out_key, self.reward(tensordict))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        td = tensordict.select("observation", "action").clone(False)
        td.set("next", next_tensordict.select("observation"))
        next_tensordict.set(self.out_key, self.reward(td))
        return next_tensordict

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, beta={self.beta}, points={self.tree.n}, out_key={self.out_key!r}"
