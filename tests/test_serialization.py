"""save_model / load_model: one directory rebuilds an identical QVIRL posterior, and refuses a wrong env."""
import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_qvirl import ContrastActions, InputStandardizer, ModelSpecError, QVIRLEncoder, QVIRLLoss, load_model, save_model
from torchrl_qvirl.envs import make_classic_env
from torchrl_qvirl.trainers.ensemble import VmappedLoss


def _transitions(n, obs_dim, action):
    return TensorDict(observation=torch.randn(n, obs_dim), action=action,
                      next=TensorDict(observation=torch.randn(n, obs_dim),
                                      terminated=torch.rand(n, 1) < 0.2, batch_size=[n]), batch_size=[n])


def _trained(loss, td, steps=5):
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    for _ in range(steps):
        out = loss(td)
        opt.zero_grad()
        (out["loss_likelihood"] + out["loss_kl"]).backward()
        opt.step()
    return loss


def test_discrete_round_trip_outputs_equal(tmp_path):
    torch.manual_seed(0)
    standardizer = InputStandardizer(torch.randn(4), torch.rand(4) + 0.5)
    loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(16, 16), activation="tanh", standardizer=standardizer),
                     alpha=2.0, gamma=0.9, prior_scale=3.0, kl="full", num_expert=321)
    td = _transitions(12, 4, torch.randint(2, (12,)))
    _trained(loss, td)
    path = save_model(tmp_path / "model", loss, env=make_classic_env("CartPole-v1"), metadata={"note": "x"})
    meta = json.loads((path / "model.json").read_text())
    assert meta["specs"]["action"]["n"] == 2 and meta["specs"]["observation"]["shape"] == [4]
    assert meta["versions"]["torchrl_qvirl"]
    loaded = load_model(path, env=make_classic_env("CartPole-v1"))
    assert loaded.num_expert == 321 and loaded.alpha == 2.0 and loaded.gamma == 0.9 and loaded.kl == "full"
    assert loaded.saved_metadata == {"note": "x"}
    assert loaded.saved_specs["action"].space.n == 2
    torch.testing.assert_close(loaded.encoder_network.module.standardizer.loc, standardizer.loc)
    for a, b in zip(loss.reward_posterior(td), loaded.reward_posterior(td)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    out_a, out_b = loss(td), loaded(td)
    for key in ("loss_likelihood", "loss_kl"):
        torch.testing.assert_close(out_a[key], out_b[key], rtol=0, atol=0)


def test_continuous_round_trip_keeps_box_and_sampler(tmp_path):
    torch.manual_seed(1)
    spec = Bounded(-torch.ones(2), torch.ones(2) * 2, shape=(2,))
    contrast = ContrastActions(action_spec=spec, num_contrast_actions=7, contrast_boundary_prob=torch.tensor([0.5, 0.0]))
    loss = QVIRLLoss(QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8,)), contrast=contrast, num_expert=10)
    td = _transitions(6, 3, torch.rand(6, 2))
    save_model(tmp_path / "m", loss, action_spec=spec)
    loaded = load_model(tmp_path / "m")
    assert loaded.num_contrast_actions == 7
    torch.testing.assert_close(loaded.action_high, torch.tensor([2.0, 2.0]))
    torch.testing.assert_close(loaded.contrast_boundary_prob, torch.tensor([0.5, 0.0]))
    torch.manual_seed(5)
    a = loss(td)["loss_likelihood"]
    torch.manual_seed(5)
    b = loaded(td)["loss_likelihood"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_new_saves_store_the_contrast_settings_as_one_entry(tmp_path):
    from torchrl_qvirl import make_posterior_policy

    spec = Bounded(-torch.ones(2), torch.ones(2), shape=(2,))
    policy = make_posterior_policy(3, spec, num_cells=(8,))
    contrast = ContrastActions(action_spec=spec, num_contrast_actions=6, kl_contrast_actions=2, proposal=policy,
                               num_proposed_contrast=3, num_next_candidates=4, contrast_boundary_prob=0.25)
    loss = QVIRLLoss(QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8,)), contrast=contrast)
    path = save_model(tmp_path / "m", loss)
    saved = json.loads((path / "model.json").read_text())["loss"]
    assert not {"action_spec", "num_contrast_actions", "proposal"} & set(saved)
    assert saved["contrast"] == {"action_spec": {"kind": "BoundedContinuous", "shape": [2], "dtype": "float32",
                                                 "low": [-1.0, -1.0], "high": [1.0, 1.0]},
                                 "num_contrast_actions": 6, "kl_contrast_actions": 2, "kl_contrast_weight": 1.0,
                                 "kl_contrast_next": "recorded", "num_proposed_contrast": 0, "num_next_candidates": 4,
                                 "contrast_boundary_prob": 0.25}
    loaded = load_model(path)  # the proposal is not saved: uniform contrasts, the same candidate counts
    assert loaded._proposal == [None] and loaded.num_proposed_contrast == 0
    assert (loaded.num_contrast_actions, loaded.num_next_candidates, loaded.kl_contrast_actions) == (6, 4, 2)
    assert loaded.contrast_boundary_prob == 0.25
    assert load_model(save_model(tmp_path / "d", _mlp_loss()))._init_args["contrast"] is None


def _as_flat_layout(path):
    """Rewrite a saved model into the layout of the saves made while QVIRLLoss took the continuous-action
    settings as flat keywords: model.json's "loss" holds action_spec (a spec summary; None for discrete
    actions), num_contrast_actions, ... beside gamma, and a tensor contrast_boundary_prob is init_tensors.pt's
    "contrast_boundary_prob"; the digests are those of the rewritten files."""
    from torchrl_qvirl.record.digests import file_sha256, write_manifest

    meta = json.loads((path / "model.json").read_text())
    group = meta["loss"].pop("contrast")
    flat = group or {"action_spec": None, "num_contrast_actions": 100, "kl_contrast_actions": 0, "kl_contrast_weight": 1.0,
                     "kl_contrast_next": "recorded", "num_proposed_contrast": 0, "num_next_candidates": None,
                     "contrast_boundary_prob": 0.0}
    tensors = torch.load(path / "init_tensors.pt", weights_only=True)
    for key in [k for k in tensors if k.startswith("contrast.")]:
        name = key.removeprefix("contrast.")
        tensors[name] = tensors.pop(key)
        flat.pop(name, None)
    meta["loss"].update(flat)
    torch.save(tensors, path / "init_tensors.pt")
    meta["files_sha256"] = {name: file_sha256(path / name) for name in ("state_dict.pt", "init_tensors.pt")}
    (path / "model.json").write_text(json.dumps(meta, indent=1))
    write_manifest(path, "model")


@pytest.mark.parametrize("kind", ["continuous", "continuous_tensor_faces", "discrete"])
def test_a_model_saved_with_flat_contrast_arguments_loads(tmp_path, kind):
    torch.manual_seed(2)
    if kind == "discrete":
        loss, td = _mlp_loss(), _transitions(6, 4, torch.randint(2, (6,)))
    else:
        spec = Bounded(-torch.ones(2), torch.ones(2) * 2, shape=(2,))
        faces = torch.tensor([0.5, 0.0]) if kind == "continuous_tensor_faces" else 0.3
        contrast = ContrastActions(action_spec=spec, num_contrast_actions=7, kl_contrast_actions=3, kl_contrast_weight=0.5,
                                   num_next_candidates=5, contrast_boundary_prob=faces)
        loss = QVIRLLoss(QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(8,)), contrast=contrast, num_expert=10)
        td = _transitions(6, 3, torch.rand(6, 2))
    _trained(loss, td, steps=3)
    path = save_model(tmp_path / "m", loss)
    _as_flat_layout(path)
    saved = json.loads((path / "model.json").read_text())["loss"]
    assert "contrast" not in saved and saved["num_contrast_actions"] == (100 if kind == "discrete" else 7)
    assert ("contrast_boundary_prob" in torch.load(path / "init_tensors.pt")) == (kind == "continuous_tensor_faces")
    loaded = load_model(path)
    assert loaded.continuous == (kind != "discrete")
    if kind != "discrete":
        assert (loaded.num_contrast_actions, loaded.kl_contrast_actions, loaded.kl_contrast_weight,
                loaded.num_next_candidates) == (7, 3, 0.5, 5)
        torch.testing.assert_close(loaded.contrast_boundary_prob, loss.contrast_boundary_prob, rtol=0, atol=0)
    torch.manual_seed(5)
    a = loss(td)
    torch.manual_seed(5)
    b = loaded(td)
    for key in ("loss_likelihood", "loss_kl", "reward_loc_mean"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    # and it saves again in the grouped layout
    again = json.loads((save_model(tmp_path / "again", loaded) / "model.json").read_text())["loss"]
    assert ("contrast" in again) and "num_contrast_actions" not in again


def test_tabular_round_trip(tmp_path):
    loss = QVIRLLoss(QVIRLEncoder.tabular(5, 3, generator=torch.Generator().manual_seed(0)),
                     prior_loc=torch.arange(5.0), num_expert=4)
    save_model(tmp_path / "t", loss)
    loaded = load_model(tmp_path / "t")
    td = TensorDict(observation=torch.eye(5)[:4], batch_size=[4])
    torch.testing.assert_close(loaded._posterior(td)[2], loss._posterior(td)[2])
    torch.testing.assert_close(loaded.prior_loc, torch.arange(5.0))


def test_vmapped_member_saves_its_own_values(tmp_path):
    losses = [QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(8,)), num_expert=10 + k) for k in range(3)]
    vloss = VmappedLoss(losses)
    member = vloss.member(2)
    save_model(tmp_path / "m2", member)
    loaded = load_model(tmp_path / "m2")
    assert loaded.num_expert == 12
    td = _transitions(5, 4, torch.randint(2, (5,)))
    torch.testing.assert_close(loaded.reward_posterior(td)[0], losses[2].reward_posterior(td)[0])


def test_spec_mismatch_and_damage_are_refused(tmp_path):
    loss = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(8,)))
    path = save_model(tmp_path / "m", loss, env=make_classic_env("CartPole-v1"))
    with pytest.raises(ModelSpecError, match="observation spec .*shape \\[6\\] vs \\[4\\]"):
        load_model(path, env=make_classic_env("Acrobot-v1"))
    with pytest.raises(FileNotFoundError, match="no saved model"):
        load_model(tmp_path / "nothing")
    (path / "model.json").write_text('{"format_version": 1, "trunc')
    with pytest.raises(ValueError, match="model.json: not valid JSON"):
        load_model(path)


def test_unsavable_models_say_why(tmp_path):
    class Custom(torch.nn.Module):
        num_actions = 2

        def forward(self, obs):
            return obs[..., :2], obs[..., :2].exp(), obs[..., :2, None].expand(*obs.shape[:-1], 2, 4)

    loss = QVIRLLoss(QVIRLEncoder(Custom()))
    with pytest.raises(TypeError, match="custom module"):
        save_model(tmp_path / "c", loss)
    callable_prior = QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=(8,)), prior_loc=lambda td: torch.zeros(td.shape))
    with pytest.raises(TypeError, match="prior_loc is a callable"):
        save_model(tmp_path / "p", callable_prior)
    with pytest.raises(TypeError, match="expects a QVIRLLoss"):
        save_model(tmp_path / "x", torch.nn.Linear(2, 2))


def test_tabular_fit_with_state_priors_round_trips(tmp_path):
    from torchrl_qvirl.envs import gridworld_experiment
    from torchrl_qvirl.trainers import fit_tabular_qvirl

    exp = gridworld_experiment("d2")
    mdp = exp.mdp
    fit = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc, exp.prior_scale,
                            kl="full", reward_parameterization="state", iterations=30)
    save_model(tmp_path / "g", fit.loss)
    loaded = load_model(tmp_path / "g")
    a, b = fit.loss(exp.demonstrations), loaded(exp.demonstrations)
    torch.testing.assert_close(a["loss_kl"], b["loss_kl"], rtol=0, atol=0)
    torch.testing.assert_close(loaded.tabular_rewards()[1], fit.loss.tabular_rewards()[1])


# ------------------------------------------------------------------ digests, refused targets, named damage
def _mlp_loss(seed=0, cells=(8,)):
    torch.manual_seed(seed)
    return QVIRLLoss(QVIRLEncoder.mlp(4, 2, num_cells=cells))


def _as_saved_before_digests(path):
    """The layout of a model saved before digests existed: no digests.json, no files_sha256 in model.json."""
    (path / "digests.json").unlink(missing_ok=True)
    meta = json.loads((path / "model.json").read_text())
    meta.pop("files_sha256", None)
    (path / "model.json").write_text(json.dumps(meta, indent=1))


def _flip_weight_exponent(path, weight: torch.Tensor) -> None:
    data = bytearray(path.read_bytes())
    at = bytes(data).find(weight.detach().numpy().tobytes())
    assert at > 0
    data[at + 3] ^= 0x01  # the first float32's exponent: a finite, wrong weight
    path.write_bytes(bytes(data))


def test_damaged_or_swapped_weights_are_refused_naming_the_file(tmp_path):
    a, b = _mlp_loss(0), _mlp_loss(1)
    pa, pb = save_model(tmp_path / "a", a), save_model(tmp_path / "b", b)
    weight = next(iter(a.state_dict().values()))
    _flip_weight_exponent(pa / "state_dict.pt", weight)
    with pytest.raises(ValueError, match=r"a/state_dict\.pt: SHA-256 differs"):
        load_model(pa)
    save_model(pa, a)
    (pa / "state_dict.pt").write_bytes((pb / "state_dict.pt").read_bytes())  # b's weights, the same shapes
    with pytest.raises(ValueError, match=r"a/state_dict\.pt: SHA-256 differs"):
        load_model(pa)
    (pa / "digests.json").write_bytes((pb / "digests.json").read_bytes())  # b's manifest too
    with pytest.raises(ValueError, match=r"a/model\.json: SHA-256 differs"):
        load_model(pa)
    (pa / "digests.json").unlink()  # no manifest: model.json still names a's weights
    with pytest.raises(ValueError, match=r"a/state_dict\.pt: SHA-256 differs from the one .*model\.json recorded"):
        load_model(pa)


def test_a_model_saved_before_digests_loads(tmp_path):
    loss = _mlp_loss()
    path = save_model(tmp_path / "m", loss)
    assert set(json.loads((path / "model.json").read_text())["files_sha256"]) == {"state_dict.pt", "init_tensors.pt"}
    assert (path / "digests.json").exists()
    _as_saved_before_digests(path)
    td = _transitions(5, 4, torch.randint(2, (5,)))
    torch.testing.assert_close(load_model(path).reward_posterior(td)[0], loss.reward_posterior(td)[0])


@pytest.mark.parametrize("file", ["state_dict.pt", "init_tensors.pt"])
@pytest.mark.parametrize("damage", ["truncated", "empty"])
def test_truncated_or_empty_tensor_files_are_named(tmp_path, file, damage):
    path = save_model(tmp_path / "m", _mlp_loss())
    data = (path / file).read_bytes()
    (path / file).write_bytes(data[: len(data) // 2] if damage == "truncated" else b"")
    with pytest.raises(ValueError, match=rf"m/{file}: SHA-256 differs"):
        load_model(path)
    _as_saved_before_digests(path)
    with pytest.raises(ValueError, match=rf"m/{file}: unreadable \(.*\); the save is damaged"):
        load_model(path)


@pytest.mark.parametrize("entry", ["specs", "encoder"])
def test_model_json_without_an_entry_is_named(tmp_path, entry):
    path = save_model(tmp_path / "m", _mlp_loss())
    meta = json.loads((path / "model.json").read_text())
    del meta[entry]
    (path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=rf"model\.json: no \['{entry}'\] entries"):
        load_model(path)


def test_another_architectures_weights_are_named(tmp_path):
    path = save_model(tmp_path / "m", _mlp_loss(cells=(8,)))
    other = save_model(tmp_path / "wide", _mlp_loss(cells=(16,)))
    _as_saved_before_digests(path)
    (path / "state_dict.pt").write_bytes((other / "state_dict.pt").read_bytes())
    with pytest.raises(ValueError, match=r"m/state_dict\.pt: weights of another architecture than .*model\.json "
                                         r"describes \(saved vs expected shapes: '[^']+' \[16, 4\] vs \[8, 4\]"):
        load_model(path)


def test_saving_refuses_a_target_that_is_not_a_model_and_keeps_siblings(tmp_path):
    loss = _mlp_loss()
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "table.md").write_text("mine")
    with pytest.raises(FileExistsError, match=r"results: holds files that are not a model this library wrote"):
        save_model(folder, loss)
    assert (folder / "table.md").read_text() == "mine"
    plain = tmp_path / "m"
    plain.write_text("mine")
    with pytest.raises(FileExistsError, match=r"m: a file is there"):
        save_model(plain, loss)
    assert plain.read_text() == "mine"
    backup = tmp_path / ".m.backup"
    backup.mkdir()
    (backup / "state_dict.pt").write_text("an older model, kept by hand")
    save_model(plain, loss, overwrite=True)
    save_model(plain, loss)  # a model of ours: replaced
    assert (backup / "state_dict.pt").read_text() == "an older model, kept by hand"
    from torchrl_qvirl.record.atomic import atomic_directory

    pool = atomic_directory(tmp_path / "pool", lambda d: (d / "meta.json").write_text("{}"), kind="demonstrations")
    with pytest.raises(FileExistsError, match=r"pool: holds files that are not a model .*names a demonstrations"):
        save_model(pool, loss)


@pytest.mark.parametrize("kind", ["unbounded", "bounded"])
def test_saved_spec_summaries_come_back_as_the_same_kind_of_spec(kind):
    """An Unbounded spec's summary carries its ±finfo.max box; it must come back Unbounded, not as a Bounded box."""
    from torchrl.data import Bounded, Unbounded

    from torchrl_qvirl.serialization import _spec_from_summary, spec_summary

    spec = Unbounded(shape=(3,)) if kind == "unbounded" else Bounded(-torch.ones(3), 2 * torch.ones(3), shape=(3,))
    back = _spec_from_summary(spec_summary(spec))
    assert type(back) is type(spec)
    assert spec_summary(back) == spec_summary(spec)
