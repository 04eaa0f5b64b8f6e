"""The ``Examples:`` blocks run as doctests: those of every module that defines an exported class or function
(``tests/api_exports.py``), and of the modules listed below."""
import doctest
import importlib

import pytest
import torch
from tensordict import TensorDict

from api_exports import defining_modules

#: Modules with Examples blocks beside the defining modules of the exports.
EXTRA_MODULES = [
    "torchrl_qvirl.modules.encoder",
    "torchrl_qvirl.modules.actor",
    "torchrl_qvirl.modules.distributions",
    "torchrl_qvirl.modules.policy",
    "torchrl_qvirl.objectives.posterior_policy",
    "torchrl_qvirl.objectives.qvirl",
    "torchrl_qvirl.objectives.avril",
    "torchrl_qvirl.objectives.reward_distillation",
    "torchrl_qvirl.modules.reward_network",
    "torchrl_qvirl.envs.qvirl_reward",
    "torchrl_qvirl.envs.action_box",
    "torchrl_qvirl.envs.seabo_reward",
    "torchrl_qvirl.trainers.iql",
    "torchrl_qvirl.record.provenance",
]
MODULES = sorted(set(EXTRA_MODULES) | set(defining_modules()))


@pytest.mark.parametrize("name", MODULES)
def test_examples_run(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    tests = [t for t in finder.find(module, globs={"torch": torch, "TensorDict": TensorDict, **vars(module)}) if t.examples]
    assert tests, f"{name} has no Examples block"
    for test in tests:
        torch.manual_seed(0)
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} doctest examples failed in {name}"
