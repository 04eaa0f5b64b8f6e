"""Factories of recipes/safety_online.py (TorchRL sota-implementations style): the config check, the env,
demonstration, model, loss and replay factories and the baselines' trainers; the ensemble members' training is
recipes/safety_members.py."""
from __future__ import annotations

from pathlib import Path

from torchrl_qvirl.objectives import BCLoss

from torchrl_qvirl import ContrastActions, InputStandardizer, QVIRLEncoder, QVIRLLoss
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.data.safety_demos import safety_demonstration_pool
from torchrl_qvirl.envs import SimulatedContrastActions
from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env
from torchrl_qvirl.modules import (action_box_standardizer, candidate_apprentices, policy_apprentices,
                                   resolve_boundary_prob)
from torchrl_qvirl.modules.action_box import box_spec, demonstration_action_box
from torchrl_qvirl.modules.baselines import CandidateArgmaxActor, make_continuous_avril_networks, make_continuous_bc_actor
from torchrl_qvirl.objectives.avril import AVRILLoss, add_next_action
from torchrl_qvirl.record import persistent_run_id
from torchrl_qvirl.trainers.checkpoint import config_checkpointer
from torchrl_qvirl.trainers.online import ApprenticeCollector, OnlineConfig, train_online, train_steps

ACTIVATIONS = ("elu", "relu", "tanh", "silu")
LOGGER_BACKENDS = ("wandb", "csv", "tensorboard", "none")


def check_config(cfg) -> None:
    """Every problem of a ``recipes/config/safety_online.yaml`` config at once (a ``ConfigError``),
    before demonstrations, training or evaluation start."""
    from config_checks import recipe_checker

    c = recipe_checker(cfg, "safety_online")
    c.valid("env.name", check_safety_task_name)
    c.choice("env.action_box", ("env", "demonstrations"), optional=True)
    c.number("env.action_box_margin", 0, optional=True)
    c.integer("demos.num_trajectories", 1)
    c.seed("demos.seed")
    c.output_dir("demos.dir")
    c.number("demos.action_noise", 0, optional=True)
    c.int_entries("model.num_cells", 1)
    c.choice("model.activation", ACTIVATIONS)
    c.integer("model.embedding_dim", 1)
    c.boolean("model.standardize")
    c.choice("model.matmul_dtype", (None, "float32", "bfloat16"), optional=True)
    c.number("model.init_scale", 0, open_min=True, optional=True)
    c.number("loss.alpha", 0, open_min=True)
    c.number("loss.gamma", 0, 1, open_max=True)
    c.number("loss.prior_scale", 0, open_min=True)
    c.integer("loss.num_contrast_actions", 1)
    c.choice("loss.kl", ("full", "meanfield"))
    c.integer("loss.kl_contrast_actions", 0)
    c.number("loss.kl_contrast_weight", 0)
    c.choice("loss.kl_contrast_next", ("recorded", "simulated"), optional=True)
    if cfg.loss.get("kl_contrast_next") == "simulated" and not cfg.loss.get("kl_contrast_actions"):
        c.problem("loss.kl_contrast_next=simulated needs loss.kl_contrast_actions=M > 0 (the simulator branches per state)")
    c.integer("loss.num_proposed_contrast", 0, cfg.loss.get("num_contrast_actions") if isinstance(
        cfg.loss.get("num_contrast_actions"), int) else None)
    c.integer("loss.num_next_candidates", 1)
    if cfg.loss.get("contrast_boundary_prob") != "auto":
        c.number("loss.contrast_boundary_prob", 0, 1)
    for key in ("iterations", "batch_size", "kl_batch_size", "collect_every", "frames_per_collect", "collect_envs",
                "kl_segment_length", "online_capacity"):
        c.integer(f"train.{key}", 1)
    c.number("train.lr", 0, open_min=True)
    c.number("train.weight_decay", 0)
    c.number("train.action_noise", 0)
    c.number("train.expert_kl_proportion", 0, 1)
    c.number("train.kl_size_factor", 0, open_min=True, allow_none=True)
    c.choice("actor.kind", ("candidates", "policy"))
    c.number("actor.quantile", 0, 1, open_min=True, open_max=True)
    c.number("actor.alpha_init", 0, open_min=True)
    c.boolean("actor.fixed_alpha")
    c.number("actor.policy_lr", 0, open_min=True)
    c.boolean("actor.propose")
    c.boolean("actor.compare_candidates")
    c.integer("actor.num_candidates", 1)
    if cfg.actor.get("boundary_prob") != "auto":
        c.number("actor.boundary_prob", 0, 1)
    c.choice("actor.proposal", (None, "bc"))
    c.integer("ensemble.members", 1, optional=True)
    if isinstance(cfg.get("ensemble", {}).get("members"), int) and cfg.ensemble.members > 1:
        if cfg.actor.get("proposal") is not None:
            c.problem("ensemble.members > 1 scores the members' mixture with uniform candidates or policies fitted to "
                      "it: it needs actor.proposal=null (the BC proposals are one member's)")
    uses_proposals = cfg.actor.get("proposal") == "bc"  # else num_proposals is unused
    c.integer("actor.num_proposals", 0, cfg.actor.get("num_candidates") if uses_proposals and isinstance(
        cfg.actor.get("num_candidates"), int) else None)
    c.number("actor.proposal_noise", 0)
    c.entries("baselines", lambda b: None if b in ("bc", "avril", "avril_online") else
              "must be one of bc, avril, avril_online", non_empty=False)
    c.integer("bc.iterations", 1)
    c.number("bc.lr", 0, open_min=True)
    c.integer("avril.iterations", 1)
    c.number("avril.lr", 0, open_min=True)
    c.number("avril.gamma", 0, 1)
    c.number("avril.lambda_td", 0)
    c.integer("eval.episodes", 1)
    c.integer("eval.num_envs", 1)
    c.seed("eval.seed")
    c.integer("eval.max_steps", 1, allow_none=True)
    c.choice("logger.backend", LOGGER_BACKENDS)
    c.choice("logger.mode", ("offline", "online", "disabled"))
    c.output_dir("logger.log_dir")
    c.seed("seed")
    c.integer("threads", 1)
    c.integer("workers", 1, optional=True)
    c.boolean("progress")
    c.output_dir("results_dir")
    c.output_dir("models_dir")
    c.checkpointing()
    c.raise_if_any()


def checkpointer(cfg, part: str):
    """``checkpoint.dir/<part>`` (None without it), tagged with the config minus the keys that do not
    change the run, so only the same command resumes."""
    return config_checkpointer(cfg, part, exclude=("checkpoint", "progress", "logger", "results_dir", "models_dir"))

def logger_run_id(cfg) -> str | None:
    """With ``checkpoint.dir``: the logger run id kept there (:func:`~torchrl_qvirl.record.persistent_run_id`),
    so a resumed run logs into the same run; else None."""
    if not cfg.get("checkpoint", {}).get("dir"):
        return None
    return persistent_run_id(cfg.checkpoint.dir)


def safety_demonstrations(cfg):
    """The zero-cost expert pool of cfg.env.name, cached under cfg.demos.dir (made by the
    privileged scripted expert when absent)."""
    return safety_demonstration_pool(cfg.env.name, cfg.demos.num_trajectories, seed=cfg.demos.seed,
                                     directory=cfg.demos.dir, progress=cfg.progress,
                                     action_noise=float(cfg.demos.get("action_noise", 0.0)))


def observation_standardizer(cfg, demos):
    """Demonstration statistics of the observation when ``cfg.model.standardize`` (else None)."""
    return InputStandardizer.from_data(demos["observation"]) if cfg.model.get("standardize", False) else None


def make_apprentice_policies(cfg, action_spec, demos, encoder):
    """``cfg.actor.kind=policy``: the mean and RA TanhNormal apprentices and their actor losses
    (:func:`~torchrl_qvirl.modules.policy_apprentices`, κ = 0 and κ = −Φ⁻¹(cfg.actor.quantile))."""
    spec = check_safety_task_name(cfg.env.name)
    return policy_apprentices(spec.obs_dim, action_spec, encoder, quantile=cfg.actor.quantile,
                              num_cells=tuple(cfg.model.num_cells), activation=cfg.model.activation,
                              standardizer=observation_standardizer(cfg, demos), alpha_init=cfg.actor.alpha_init,
                              fixed_alpha=cfg.actor.fixed_alpha)


def recipe_action_spec(cfg, env_action_spec, demos):
    """The box every method acts and draws candidates in: ``env.action_box=env``, the env's;
    ``demonstrations``, the box the demonstrations span widened by ``env.action_box_margin`` of its
    width (:func:`~torchrl_qvirl.modules.action_box.demonstration_action_box`)."""
    if cfg.env.get("action_box", "env") == "env":
        return env_action_spec
    return demonstration_action_box(demos["action"], env_action_spec, margin=cfg.env.get("action_box_margin", 0.0))


def box_standardizer(cfg, action_spec):
    """``env.action_box=demonstrations``: the encoder sees actions mapped from that box onto [−1, 1]
    (:func:`~torchrl_qvirl.modules.action_box_standardizer`), so a box 0.04 wide does not shrink the action's
    input to the network 25-fold (without it the Car likelihood stayed at log 101 for 8000 steps:
    ``results/safety_study.md``); None with the env's box, or where the box is already [−1, 1]."""
    if cfg.env.get("action_box", "env") == "env":
        return None
    return action_box_standardizer(action_spec)


def boundary_prob(value, demos, action_spec):
    """A config's ``contrast_boundary_prob`` / ``boundary_prob``: a number as given, or ``"auto"``, the
    demonstrated actions' share on each face of the box (:func:`~torchrl_qvirl.modules.resolve_boundary_prob`)."""
    return resolve_boundary_prob(value, demos["action"] if value == "auto" else None, action_spec)


def contrast_actions(cfg, action_spec, demos, mean_policy=None) -> ContrastActions:
    """The loss's sampled action sets (App. B.3) from the ``loss.*`` config keys, in ``action_spec``'s box:
    ``loss.num_contrast_actions``, the KL contrasts (``loss.kl_contrast_*``), the face share
    (``loss.contrast_boundary_prob``, a number or ``auto``) and, with ``actor.kind=policy actor.propose=true``,
    ``mean_policy`` proposing ``loss.num_proposed_contrast`` contrasts and Eq. 6's next action among
    ``loss.num_next_candidates``."""
    proposals = {}
    if cfg.actor.get("kind", "candidates") == "policy" and cfg.actor.propose:
        proposals = dict(proposal=mean_policy, num_proposed_contrast=cfg.loss.num_proposed_contrast,
                         num_next_candidates=cfg.loss.num_next_candidates)
    return ContrastActions(action_spec=action_spec, num_contrast_actions=cfg.loss.num_contrast_actions,
                           kl_contrast_actions=cfg.loss.get("kl_contrast_actions", 0),
                           kl_contrast_weight=cfg.loss.get("kl_contrast_weight", 1.0),
                           kl_contrast_next=cfg.loss.get("kl_contrast_next", "recorded"),
                           contrast_boundary_prob=boundary_prob(cfg.loss.get("contrast_boundary_prob", 0.0), demos, action_spec),
                           **proposals)


def make_qvirl(cfg, action_spec, demos, proposal=None):
    """Encoder, loss, replay (expert + online storage), the two apprentices (mean, RA) and their
    policy losses (``{}`` for candidate apprentices). ``cfg.actor.kind=candidates``: argmax over
    uniform candidates, ``cfg.actor.num_proposals`` of them around a ``proposal`` policy's action
    when one is given; ``policy``: TanhNormal apprentices, with ``cfg.actor.propose`` the mean one
    proposing the loss's next-state action and ``cfg.loss.num_proposed_contrast`` contrast actions."""
    spec = check_safety_task_name(cfg.env.name)
    encoder = QVIRLEncoder.mlp(spec.obs_dim, None, action_dim=spec.action_dim, embedding_dim=cfg.model.embedding_dim,
                               num_cells=tuple(cfg.model.num_cells), activation=cfg.model.activation,
                               standardizer=observation_standardizer(cfg, demos), init_scale=cfg.model.get("init_scale", 1.0),
                               action_standardizer=box_standardizer(cfg, action_spec),
                               matmul_dtype=cfg.model.get("matmul_dtype", None))
    kind = cfg.actor.get("kind", "candidates")
    policies, policy_losses = make_apprentice_policies(cfg, action_spec, demos, encoder) if kind == "policy" else ({}, {})
    loss = QVIRLLoss(encoder, alpha=cfg.loss.alpha, gamma=cfg.loss.gamma, prior_loc=0.0, prior_scale=cfg.loss.prior_scale,
                     num_expert=demos.batch_size[0], kl=cfg.loss.get("kl", "meanfield"),
                     contrast=contrast_actions(cfg, action_spec, demos, policies.get("QVIRL-mean")))
    p = cfg.train.expert_kl_proportion
    replay = QVIRLReplay(demos, online_capacity=cfg.train.online_capacity, batch_size=cfg.train.batch_size,
                         kl_batch_size=cfg.train.kl_batch_size, proportions={"expert": p, "online": 1.0 - p},
                         seed=cfg.seed, kl_segment_length=cfg.train.get("kl_segment_length", 1),
                         kl_effective_size=(cfg.train.kl_size_factor * demos.batch_size[0]) if cfg.train.get("kl_size_factor") else None)
    candidates = apprentice_candidates(cfg, demos, action_spec)
    if proposal is not None:
        candidates |= dict(proposal=proposal, num_proposals=cfg.actor.num_proposals,
                           proposal_noise=cfg.actor.proposal_noise)
    actors = candidate_apprentices(encoder, quantile=cfg.actor.quantile, **candidates)
    if kind == "policy":
        candidate_actors = actors if cfg.actor.compare_candidates else {}
        actors = dict(policies) | {f"{name} (candidates)": actor for name, actor in candidate_actors.items()}
    return loss, replay, actors, policy_losses


def apprentice_candidates(cfg, demos, action_spec) -> dict:
    """The candidate apprentices' ``QVIRLActor`` keywords: the box, ``actor.num_candidates`` and its face share."""
    return dict(spec=action_spec, num_candidates=cfg.actor.num_candidates,
                boundary_prob=boundary_prob(cfg.actor.get("boundary_prob", 0.0), demos, action_spec))


def saved_posterior_candidates(cfg, loss, action_spec) -> dict:
    """The recipe's candidate settings for a posterior loaded with ``load_model`` (its face share is the loss's:
    ``auto`` gave the loss and the actor the same demonstrations' share), in the loss's own action box (the
    demonstrations' one under ``env.action_box=demonstrations``) inside ``action_spec``'s shape."""
    return dict(spec=box_spec(loss.action_low, loss.action_high, action_spec), num_candidates=cfg.actor.num_candidates, boundary_prob=loss.contrast_boundary_prob)


def posterior_arguments(parser):
    """``--models DIR`` (a ``models_dir`` of recipes/safety_online.py), ``--task``, ``--seeds`` of the study scripts."""
    parser.add_argument("--models", type=Path, required=True)
    parser.add_argument("--task", default="SafetyPointGoal1-v0")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    return parser


def bc_actor(cfg, action_spec, demos):
    """The recipe's (untrained) BC actor: an MLP onto ``action_spec``'s box over standardised observations."""
    spec = check_safety_task_name(cfg.env.name)
    return make_continuous_bc_actor(spec.obs_dim, action_spec, num_cells=tuple(cfg.model.num_cells),
                                    activation=cfg.model.activation, standardizer=observation_standardizer(cfg, demos))


def train_bc(cfg, action_spec, demos, logger=None, part: str = "bc"):
    """Behavioural cloning with TorchRL's BCLoss (deterministic actor, L2), on the demonstrations only
    (logged and checkpointed as ``part``)."""
    actor = bc_actor(cfg, action_spec, demos)
    loss = BCLoss(actor, loss_function="l2")
    replay = QVIRLReplay(demos, batch_size=cfg.train.batch_size, seed=cfg.seed + 1)
    train_steps(loss, lambda: replay.expert.sample(cfg.train.batch_size), cfg.bc.iterations, lr=cfg.bc.lr,
                weight_decay=cfg.train.weight_decay, logger=logger, prefix=part, progress=cfg.progress,
                checkpoint=checkpointer(cfg, part), stateful={"replay": replay})
    return actor


def train_avril(cfg, action_spec, demos, make_env, logger=None, online: bool = False):
    """AVRIL (offline, the reference code's defaults) or AVRIL-online (App. D.3: TD and KL terms on
    expert + own-apprentice transitions) with (s, a) Q-network and uniform contrast actions."""
    spec = check_safety_task_name(cfg.env.name)
    q_net, r_net = make_continuous_avril_networks(spec.obs_dim, spec.action_dim, num_cells=tuple(cfg.model.num_cells),
                                                  activation=cfg.model.activation,
                                                  standardizer=observation_standardizer(cfg, demos))
    loss = AVRILLoss(q_net, r_net, gamma=cfg.avril.gamma, lambda_td=cfg.avril.lambda_td, prior_scale=cfg.loss.prior_scale,
                     contrast=ContrastActions(action_spec=action_spec, num_contrast_actions=cfg.loss.num_contrast_actions))
    actor = CandidateArgmaxActor(q_net, action_spec, num_candidates=cfg.actor.num_candidates)
    demos = add_next_action(demos.clone())
    if not online:
        replay = QVIRLReplay(demos, batch_size=cfg.train.batch_size, seed=cfg.seed + 2)
        train_steps(loss, lambda: replay.expert.sample(cfg.train.batch_size), cfg.avril.iterations, lr=cfg.avril.lr,
                    weight_decay=cfg.train.weight_decay, logger=logger, prefix="avril", progress=cfg.progress,
                    checkpoint=checkpointer(cfg, "avril"), stateful={"replay": replay})
        return actor
    p = cfg.train.expert_kl_proportion
    replay = QVIRLReplay(demos.exclude(("next", "action"), ("next", "has_action")), online_capacity=cfg.train.online_capacity,
                         batch_size=cfg.train.batch_size, kl_batch_size=cfg.train.kl_batch_size,
                         proportions={"expert": p, "online": 1.0 - p}, seed=cfg.seed + 3)
    run = OnlineConfig(iterations=cfg.avril.iterations, lr=cfg.avril.lr, weight_decay=cfg.train.weight_decay,
                       collect_every=cfg.train.collect_every, frames_per_collect=cfg.train.frames_per_collect,
                       action_noise=cfg.train.action_noise, num_envs=cfg.train.get("collect_envs", 1), seed=cfg.seed)
    train_online(loss, replay, make_env, actor, run, logger=logger, progress=cfg.progress, prefix="avril_online",
                 checkpoint=checkpointer(cfg, "avril_online"), action_spec=action_spec)
    return actor


def collection_env(cfg, demos, action_spec):
    """The env factory the apprentice collects from: the task, plus (``loss.kl_contrast_next=simulated``)
    :class:`~torchrl_qvirl.envs.SimulatedContrastActions` branching ``loss.kl_contrast_actions``
    actions (with the loss's face share) from every state it reaches."""
    name = cfg.env.name
    if cfg.loss.get("kl_contrast_next", "recorded") != "simulated":
        return lambda: make_safety_env(name)
    p = boundary_prob(cfg.loss.get("contrast_boundary_prob", 0.0), demos, action_spec)

    def make():
        env = make_safety_env(name)
        env.append_transform(SimulatedContrastActions(int(cfg.loss.kl_contrast_actions), boundary_prob=p, seed=cfg.seed))
        return env

    return make


def make_collector(cfg, seed: int, demos, action_spec, actor, replay) -> ApprenticeCollector:
    """The online collection of the posterior's training: ``actor`` perturbed by ``train.action_noise``
    (within ``action_spec``), ``train.frames_per_collect`` frames from ``train.collect_envs`` envs of
    :func:`collection_env` seeded with ``seed``, into ``replay``'s online storage."""
    return ApprenticeCollector(collection_env(cfg, demos, action_spec), actor, replay,
                               frames_per_collect=cfg.train.frames_per_collect, action_noise=cfg.train.action_noise,
                               num_envs=cfg.train.get("collect_envs", 1), seed=seed, action_spec=action_spec)
