"""TorchRL's LossModule conventions, tested as pytorch/rl's test/objectives/ tests them (test_dqn.py,
test_iql.py): ``in_keys`` are exactly what ``forward`` reads, ``set_keys`` with nested keys, the
keyword/positional call of :func:`tensordict.nn.dispatch` (a tuple in ``out_keys`` order,
``select_out_keys`` honoured), ``deterministic_sampling_mode``, ``vmap_randomness``,
``reset_parameters_recursive``, and the dataset sizes in the ``state_dict``."""
from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.utils import unravel_key
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.modules.baselines import make_avril_networks, make_continuous_avril_networks
from torchrl_qvirl.objectives.avril import AVRILLoss, add_next_action
from torchrl_qvirl.trainers.ensemble import VmappedLoss

from continuous_helpers import KnownPosterior

OBS, ACT, NUM_ACTIONS, NUM_STATES, M = 3, 2, 2, 5, 3
SPEC = Bounded(low=-torch.ones(ACT), high=torch.ones(ACT), shape=(ACT,))


# ---------------------------------------------------------------------------------------------- data
def transitions(n=6, seed=0, continuous=False, tabular=False, obs_key="observation", action_key="action"):
    """Expert transitions of one trajectory with every entry any loss here may read (``("next", "action")``
    and ``("next", "has_action")`` from :func:`add_next_action`, simulated contrast branches)."""
    gen = torch.Generator().manual_seed(seed)
    if tabular:
        obs = nn.functional.one_hot(torch.randint(NUM_STATES, (n,), generator=gen), NUM_STATES).float()
        next_obs = nn.functional.one_hot(torch.randint(NUM_STATES, (n,), generator=gen), NUM_STATES).float()
    else:
        obs, next_obs = torch.randn(n, OBS, generator=gen), torch.randn(n, OBS, generator=gen)
    action = (2 * torch.rand(n, ACT, generator=gen) - 1) if continuous else torch.randint(NUM_ACTIONS, (n,), generator=gen)
    td = TensorDict({obs_key: obs, action_key: action, "traj_id": torch.zeros(n, dtype=torch.long),
                     "contrast_action": 2 * torch.rand(n, M, ACT, generator=gen) - 1,
                     "contrast_next_observation": torch.randn(n, M, OBS, generator=gen),
                     ("next", obs_key): next_obs,
                     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, batch_size=[n])
    return add_next_action(td, action_key)


def _known_encoder():
    return QVIRLEncoder(KnownPosterior(OBS, ACT), in_keys=("observation", "action"), num_actions=None)


def _tabular_qvirl():
    transition = torch.softmax(torch.randn(NUM_STATES, NUM_ACTIONS, NUM_STATES, generator=torch.Generator().manual_seed(1)), -1)
    return QVIRLLoss(QVIRLEncoder.tabular(NUM_STATES, NUM_ACTIONS, generator=torch.Generator().manual_seed(0)),
                     transition=transition, terminal=torch.zeros(NUM_STATES, dtype=torch.bool),
                     state_observations=torch.eye(NUM_STATES))


def _avril(continuous=False, next_action="demonstrated"):
    torch.manual_seed(0)
    if continuous:
        q_net, r_net = make_continuous_avril_networks(OBS, ACT, num_cells=(8,))
        return AVRILLoss(q_net, r_net, next_action=next_action,
                         contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4))
    q_net, r_net = make_avril_networks(OBS, NUM_ACTIONS, num_cells=(8,))
    return AVRILLoss(q_net, r_net, next_action=next_action)


def _expert(td):
    return TensorDict(expert=td, batch_size=[])


#: name -> (loss factory, input factory: the full input of one strictly-batch call)
CASES = {
    "qvirl_discrete": (lambda: QVIRLLoss(QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)), num_expert=50),
                       lambda: _expert(transitions())),
    "qvirl_tabular": (_tabular_qvirl, lambda: _expert(transitions(tabular=True))),
    "qvirl_alpha_learn": (lambda: QVIRLLoss(QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)), alpha="learn"),
                          lambda: _expert(transitions())),
    "qvirl_continuous": (lambda: QVIRLLoss(QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(8,)),
                                           contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4)),
                         lambda: _expert(transitions(continuous=True))),
    "qvirl_continuous_generic": (lambda: QVIRLLoss(_known_encoder(), contrast=ContrastActions(
                                     action_spec=SPEC, num_contrast_actions=4, kl_contrast_actions=M)),
                                 lambda: _expert(transitions(continuous=True))),
    "qvirl_continuous_simulated": (lambda: QVIRLLoss(QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(8,)),
                                                     contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4,
                                                                              kl_contrast_actions=M, kl_contrast_next="simulated")),
                                   lambda: _expert(transitions(continuous=True))),
    "avril_demonstrated": (_avril, transitions),
    "avril_max": (lambda: _avril(next_action="max"), transitions),
    "avril_continuous_demonstrated": (lambda: _avril(continuous=True), lambda: transitions(continuous=True)),
    "avril_continuous_max": (lambda: _avril(continuous=True, next_action="max"), lambda: transitions(continuous=True)),
}
SAMPLING = {"qvirl_alpha_learn", "qvirl_continuous", "qvirl_continuous_generic", "qvirl_continuous_simulated",
            "avril_continuous_demonstrated", "avril_continuous_max"}


def _assert_same(a, b):
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        torch.testing.assert_close(a[key], b[key], msg=key)


# ------------------------------------------------------------------------------------------ in_keys
@pytest.mark.parametrize("case", sorted(CASES))
def test_in_keys_are_flat_and_listed_once(case):
    loss = CASES[case][0]()
    keys = loss.in_keys
    assert len(keys) == len(set(keys)), keys
    for key in keys:
        assert key == unravel_key(key), f"{key!r} is not a flat nested key"


@pytest.mark.parametrize("case", sorted(CASES))
def test_forward_reads_exactly_the_in_keys(case):
    """As TorchRL's tests: a TensorDict holding exactly ``in_keys`` is enough, and one missing any raises."""
    make_loss, make_input = CASES[case]
    loss, full = make_loss(), make_input()
    exact = full.select(*loss.in_keys)
    torch.manual_seed(0)
    out = exact_out = loss(exact)
    assert all(torch.isfinite(out[k]).all() for k in loss.out_keys)
    torch.manual_seed(0)
    _assert_same(loss(full), exact_out)  # the entries outside in_keys are not read
    for key in loss.in_keys:
        with pytest.raises(KeyError):
            loss(exact.exclude(key))


def test_avril_demonstrated_next_action_is_an_in_key():
    keys = _avril().in_keys
    assert ("next", "action") in keys and ("next", "has_action") in keys
    keys = _avril(next_action="max").in_keys
    assert ("next", "action") not in keys and ("next", "has_action") not in keys


def test_continuous_qvirl_lists_the_expert_action_once_and_no_next_action():
    keys = CASES["qvirl_continuous"][0]().in_keys
    assert keys.count(("expert", "action")) == 1
    assert ("expert", "next", "action") not in keys  # only (s', candidate actions) are scored


def test_known_dynamics_in_keys_have_no_next_state():
    """With known dynamics the KL runs over every (s, a) of the MDP: the expert's next states are not read."""
    assert _tabular_qvirl().in_keys == [("expert", "observation"), ("expert", "action")]


# ----------------------------------------------------------------------------------------- set_keys
def test_set_keys_unravels_nested_keys():
    loss = QVIRLLoss(QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)))
    loss.set_keys(action=("agent", ("act",)), expert=("data", "expert"))
    assert loss.tensor_keys.action == ("agent", "act")
    assert loss.tensor_keys.expert == ("data", "expert")
    loss.set_keys(terminated=("done_flags",))
    assert loss.tensor_keys.terminated == "done_flags"
    loss.set_keys(terminated=None)  # None restores the default, as in TorchRL
    assert loss.tensor_keys.terminated == "terminated"
    assert loss.in_keys == [("data", "expert", "observation"), ("data", "expert", "agent", "act"),
                            ("data", "expert", "next", "observation"), ("data", "expert", "next", "terminated")]


@pytest.mark.parametrize("continuous", [False, True])
def test_qvirl_nested_keys_give_the_default_keys_numbers(continuous):
    """Observation at ("agent", "obs") (the encoder's key) and action at ("agent", "act") (set_keys):
    flat in_keys, a TensorDict holding exactly them works, and the numbers are those of the default keys."""
    torch.manual_seed(0)
    kw = dict(contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4)) if continuous else {}
    base = QVIRLEncoder.mlp(OBS, None if continuous else NUM_ACTIONS, action_dim=ACT if continuous else None, num_cells=(8,))
    nested_enc = QVIRLEncoder.mlp(OBS, None if continuous else NUM_ACTIONS, action_dim=ACT if continuous else None,
                                  num_cells=(8,), observation_key=("agent", "obs"), action_key=("agent", "act"))
    nested_enc.load_state_dict(base.state_dict())
    plain, nested = QVIRLLoss(base, **kw), QVIRLLoss(nested_enc, **kw)
    nested.set_keys(action=("agent", "act"))
    assert ("expert", "agent", "obs") in nested.in_keys and ("expert", "next", "agent", "obs") in nested.in_keys
    assert ("expert", "agent", "act") in nested.in_keys
    assert all(k == unravel_key(k) for k in nested.in_keys)
    data = transitions(continuous=continuous)
    nested_data = transitions(continuous=continuous, obs_key=("agent", "obs"), action_key=("agent", "act"))
    torch.manual_seed(1)
    ref = plain(_expert(data))
    torch.manual_seed(1)
    _assert_same(nested(_expert(nested_data).select(*nested.in_keys)), ref)
    with torch.no_grad():
        torch.manual_seed(2)
        ref_r = plain.reward_posterior(data)
        torch.manual_seed(2)
        for a, b in zip(nested.reward_posterior(nested_data), ref_r):
            torch.testing.assert_close(a, b)


def test_avril_nested_keys():
    torch.manual_seed(0)
    q_net, r_net = make_avril_networks(OBS, NUM_ACTIONS, num_cells=(8,), observation_key=("agent", "obs"))
    loss = AVRILLoss(q_net, r_net)
    loss.set_keys(action=("agent", "act"), has_action=("agent", ("has",)))
    assert loss.tensor_keys.has_action == ("agent", "has")
    assert loss.in_keys == [("agent", "obs"), ("agent", "act"), ("next", "agent", "obs"), ("next", "terminated"),
                            ("next", "agent", "act"), ("next", "agent", "has")]
    data = transitions(obs_key=("agent", "obs"), action_key=("agent", "act"))
    data.rename_key_(("next", "has_action"), ("next", "agent", "has"))
    out = loss(data.select(*loss.in_keys))
    ref_q, ref_r = make_avril_networks(OBS, NUM_ACTIONS, num_cells=(8,))
    ref_q.load_state_dict(q_net.state_dict())
    ref_r.load_state_dict(r_net.state_dict())
    _assert_same(out, AVRILLoss(ref_q, ref_r)(transitions()))


# --------------------------------------------------------------------------------- dispatch (kwargs)
def _kwarg_name(key):
    key = unravel_key(key)
    return key if isinstance(key, str) else "_".join(key)


@pytest.mark.parametrize("case", sorted(CASES))
def test_dispatch_call_returns_out_keys_in_order(case):
    """``loss(expert_observation=..., expert_action=..., ...)`` (keywords named after the in_keys) and the
    positional call give the TensorDict call's numbers as a tuple in ``out_keys`` order; after
    ``select_out_keys`` only the selected ones."""
    make_loss, make_input = CASES[case]
    loss, td = make_loss(), make_input()
    exact = td.select(*loss.in_keys)
    torch.manual_seed(0)
    ref = loss(exact)
    kwargs = {_kwarg_name(k): exact.get(k) for k in loss.in_keys}
    torch.manual_seed(0)
    out = loss(**kwargs)
    assert isinstance(out, tuple) and len(out) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, out):
        torch.testing.assert_close(value, ref[key], msg=key)
    torch.manual_seed(0)
    positional = loss(*[exact.get(k) for k in loss.in_keys])
    for key, value in zip(loss.out_keys, positional):
        torch.testing.assert_close(value, ref[key], msg=key)

    selected = ["loss_kl", "loss_likelihood"]
    loss.select_out_keys(*selected)
    assert set(loss.out_keys) == set(selected)
    torch.manual_seed(0)
    out = loss(**kwargs)
    assert len(out) == 2
    for key, value in zip(loss.out_keys, out):
        torch.testing.assert_close(value, ref[key], msg=key)
    torch.manual_seed(0)
    td_out = loss(exact)
    assert set(td_out.keys()) == set(selected)


@pytest.mark.parametrize("encoder", ["mlp", "generic"])
def test_continuous_qvirl_tensor_call(encoder):
    """The call of TorchRL's tests, ``loss(expert_observation=..., expert_action=..., expert_next_observation=...,
    expert_next_terminated=...)``, and the same four tensors positionally."""
    loss = CASES["qvirl_continuous" if encoder == "mlp" else "qvirl_continuous_generic"][0]()
    td = transitions(continuous=True)
    tensors = (td["observation"], td["action"], td["next", "observation"], td["next", "terminated"])
    torch.manual_seed(0)
    ref = loss(_expert(td))
    for call in (lambda: loss(expert_observation=tensors[0], expert_action=tensors[1],
                              expert_next_observation=tensors[2], expert_next_terminated=tensors[3]),
                 lambda: loss(*tensors)):
        torch.manual_seed(0)
        out = call()
        assert len(out) == len(loss.out_keys)
        for key, value in zip(loss.out_keys, out):
            torch.testing.assert_close(value, ref[key], msg=key)


def test_avril_demonstrated_tensor_call():
    loss = _avril()
    td = transitions()
    ref = loss(td)
    out = loss(observation=td["observation"], action=td["action"], next_observation=td["next", "observation"],
               next_terminated=td["next", "terminated"], next_action=td["next", "action"],
               next_has_action=td["next", "has_action"])
    for key, value in zip(loss.out_keys, out):
        torch.testing.assert_close(value, ref[key], msg=key)


# ---------------------------------------------------------------------- deterministic_sampling_mode
class _RecordingKnown(KnownPosterior):
    def __init__(self):
        super().__init__(OBS, ACT)
        self.seen = []

    def forward(self, observation, action):
        self.seen.append(exploration_type())
        return super().forward(observation, action)


def _recording_hook(seen):
    return lambda module, args, out: seen.append(exploration_type())


@pytest.mark.parametrize("encoder", ["generic", "mlp"])
def test_continuous_networks_run_under_the_loss_sampling_mode(encoder):
    """Every encoder call of the continuous loss (forward, and reward_posterior: Eq. 6's argmax over
    next-state candidates and Eq. 15) runs under ``deterministic_sampling_mode``, as TorchRL runs its losses."""
    if encoder == "generic":
        module = _RecordingKnown()
        enc, seen = QVIRLEncoder(module, in_keys=("observation", "action"), num_actions=None), module.seen
    else:
        enc, seen = QVIRLEncoder.mlp(OBS, None, action_dim=ACT, num_cells=(8,)), []
        enc.module.module.body[1].register_forward_hook(_recording_hook(seen))  # the hidden activation
    loss = QVIRLLoss(enc, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4))
    assert loss.deterministic_sampling_mode == ExplorationType.DETERMINISTIC
    for mode in (ExplorationType.MEAN, ExplorationType.RANDOM):
        loss.deterministic_sampling_mode = mode
        data = transitions(continuous=True)
        seen.clear()
        loss(_expert(data))
        assert seen and all(s == mode for s in seen), seen
        seen.clear()
        with torch.no_grad():
            loss.reward_posterior(data)
        assert seen and all(s == mode for s in seen), seen


def test_discrete_and_tabular_reward_methods_run_under_the_loss_sampling_mode():
    seen = []
    loss = QVIRLLoss(QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)))
    loss.encoder_network.module.body[1].register_forward_hook(_recording_hook(seen))
    loss.deterministic_sampling_mode = ExplorationType.MEAN
    loss.reward_posterior(transitions())
    assert seen and all(s == ExplorationType.MEAN for s in seen)
    tabular = _tabular_qvirl()
    tabular.deterministic_sampling_mode = ExplorationType.MEAN
    modes = []
    tabular.encoder_network.register_forward_hook(_recording_hook(modes))
    tabular.tabular_rewards()
    assert modes == [ExplorationType.MEAN]


# -------------------------------------------------------------------------------- vmap_randomness
@pytest.mark.parametrize("case", sorted(CASES))
def test_vmap_randomness_reports_whether_the_loss_samples(case):
    loss = CASES[case][0]()
    assert loss.vmap_randomness == ("different" if case in SAMPLING else "error")


def test_vmap_randomness_keeps_torchrl_detection_and_setter():
    class _Seq(nn.Module):  # returns the triple through a dropout (a TorchRL "random module")
        num_actions = NUM_ACTIONS

        def __init__(self):
            super().__init__()
            self.drop, self.net = nn.Dropout(0.1), QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)).module

        def forward(self, observation):
            return self.net(self.drop(observation))

    assert QVIRLLoss(QVIRLEncoder(_Seq())).vmap_randomness == "different"
    loss = CASES["qvirl_continuous"][0]()
    loss.set_vmap_randomness("same")
    assert loss.vmap_randomness == "same"


@pytest.mark.parametrize("case", ["qvirl_discrete", "qvirl_tabular", "qvirl_alpha_learn", "qvirl_continuous",
                                  "qvirl_continuous_generic", "avril_max", "avril_continuous_max"])
def test_torch_vmap_with_the_loss_own_randomness(case):
    """Two stacked copies under torch.vmap with ``randomness=loss.vmap_randomness``: runs, and a loss
    without random draws gives each copy's separate numbers."""
    make_loss, make_input = CASES[case]
    losses = [make_loss(), make_loss()]
    td = make_input()
    vloss = VmappedLoss(losses, randomness=losses[0].vmap_randomness)
    out = vloss(torch.stack([td, td]))
    assert out.batch_size == (2,)
    assert all(torch.isfinite(out[k]).all() for k in losses[0].out_keys)
    if case not in SAMPLING:
        _assert_same(out[0], losses[0](td))


# ------------------------------------------------------------------------- reset_parameters_recursive
def _perturb(params):
    with torch.no_grad():
        for value in params.values(True, True):
            value.add_(0.5)


@pytest.mark.parametrize("continuous", [False, True])
def test_reset_parameters_recursive_reapplies_the_mlp_initialisation(continuous):
    init_scale = 0.3
    enc = QVIRLEncoder.mlp(OBS, None if continuous else NUM_ACTIONS, action_dim=ACT if continuous else None,
                           num_cells=(8, 8), init_scale=init_scale)
    loss = QVIRLLoss(enc, contrast=ContrastActions(action_spec=SPEC, num_contrast_actions=4) if continuous else None)
    params = loss.encoder_network_params
    _perturb(params)
    before = params.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss.reset_parameters_recursive()
    for key in params.keys(True, True):
        assert not torch.equal(params[key], before[key]), key
    heads = 1 if continuous else NUM_ACTIONS
    bias = [v for k, v in params.items(True, True) if k[-1] == "bias"][-1].view(heads, -1)
    torch.testing.assert_close(bias[:, 1], torch.full((heads,), math.log(init_scale)))
    # the encoder (the loss's parameters) starts at σ_Q ≈ init_scale again
    data = transitions(continuous=continuous)
    out = loss(_expert(data))
    assert torch.isfinite(out["loss_likelihood"])


def test_reset_parameters_recursive_resets_the_tabular_encoder():
    init_scale = 0.3
    enc = QVIRLEncoder.tabular(NUM_STATES, NUM_ACTIONS, init_scale=init_scale, embedding_init_std=0.5)
    loss = QVIRLLoss(enc)
    params = loss.encoder_network_params
    _perturb(params)
    before = params.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # TorchRL warns when no submodule could be reset
        loss.reset_parameters_recursive()
    torch.testing.assert_close(params["module", "loc"], torch.zeros(NUM_STATES, NUM_ACTIONS))
    torch.testing.assert_close(params["module", "log_scale"], torch.full((NUM_STATES, NUM_ACTIONS), math.log(init_scale)))
    assert not torch.equal(params["module", "embedding"], before["module", "embedding"])
    # the loss's (functional) parameters are the reset ones: σ_Q = init_scale everywhere
    out = loss(_expert(transitions(tabular=True)))
    torch.testing.assert_close(out["q_scale_mean"], torch.tensor(init_scale))


# ----------------------------------------------------------------------------- dataset sizes (state)
def _discrete_loss(**kw):
    torch.manual_seed(0)
    return QVIRLLoss(QVIRLEncoder.mlp(OBS, NUM_ACTIONS, num_cells=(8,)), **kw)


def _batch():
    td = transitions(n=6)
    return TensorDict(expert=td, kl=transitions(n=4, seed=1), batch_size=[])


def test_set_dataset_sizes_travel_with_the_state_dict():
    saved = _discrete_loss()
    saved.set_dataset_sizes(num_expert=1000, num_kl=300)
    loaded = _discrete_loss()
    loaded.load_state_dict(saved.state_dict())
    assert (loaded.num_expert, loaded.num_kl) == (1000, 300)
    _assert_same(loaded(_batch()), saved(_batch()))
    # and the other way: a loss without sizes loaded into one built with sizes takes the batches as the sets
    unset = _discrete_loss()
    sized = _discrete_loss(num_expert=20, num_kl=10)
    sized.load_state_dict(unset.state_dict())
    assert (sized.num_expert, sized.num_kl) == (None, None)
    _assert_same(sized(_batch()), unset(_batch()))


def test_state_dict_without_dataset_sizes_still_loads():
    """A state dict saved before the sizes were in it: loads (strict), keeping the constructor's sizes."""
    saved = _discrete_loss()
    old = {k: v for k, v in saved.state_dict().items() if k != "dataset_sizes"}
    loaded = _discrete_loss(num_expert=1000)
    result = loaded.load_state_dict(old)
    assert not result.missing_keys and not result.unexpected_keys
    assert (loaded.num_expert, loaded.num_kl) == (1000, None)
    _assert_same(loaded(_batch()), _discrete_loss(num_expert=1000)(_batch()))


def test_set_dataset_sizes_must_be_positive():
    loss = _discrete_loss()
    with pytest.raises(ValueError, match="positive dataset size"):
        loss.set_dataset_sizes(num_expert=0)
    with pytest.raises(ValueError, match="positive dataset size"):
        loss.set_dataset_sizes(num_kl=-3)
    assert (loss.num_expert, loss.num_kl) == (None, None)
