"""Uniform-random baseline returns (CLASSIC_CONTROL_RETURNS[...]["random_return"], torchrl_qvirl.paper).

    python results/experts/random_returns.py      # writes results/experts/random_returns.json
"""
import json
import logging
import shlex
import sys

import torch

from torchrl_qvirl.experts.classic import UniformRandomPolicy, evaluate_policy
from torchrl_qvirl.envs.classic_control import CLASSIC_CONTROL_ENVS

logging.getLogger("torchrl").setLevel(logging.WARNING)
torch.set_num_threads(1)
out = {}
for name in CLASSIC_CONTROL_ENVS:
    r = evaluate_policy(name, UniformRandomPolicy(name, seed=0), num_episodes=100, seed=100_000)
    out[name] = {"mean_return": r["mean_reward"], "std_return": r["std_reward"], "eval_episodes": 100, "eval_seed": 100_000,
                 "policy": "UniformRandomPolicy(seed=0)"}
    print(f"{name}: {r['mean_reward']:.2f} ± {r['std_reward']:.2f}")
out["command"] = "python " + " ".join(shlex.quote(a) for a in sys.argv)
with open("results/experts/random_returns.json", "w") as f:
    json.dump(out, f, indent=1)
