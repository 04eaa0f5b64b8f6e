"""Experts that make demonstrations: trained classic-control policies and privileged scripted
Safety Gymnasium controllers (planning, per-task controllers, the TorchRL policy around them), and the
point-mass hazard env's path follower."""
from torchrl_qvirl.experts.classic import UniformRandomPolicy, evaluate_policy, load_expert, make_expert_policy, save_expert
from torchrl_qvirl.experts.point_mass import PointMassHazardExpert
from torchrl_qvirl.experts.safety import NoScriptedExpertError, SafetyScriptedExpert, evaluate_safety_expert, make_safety_expert

__all__ = [
    "NoScriptedExpertError",
    "PointMassHazardExpert",
    "SafetyScriptedExpert",
    "UniformRandomPolicy",
    "evaluate_policy",
    "evaluate_safety_expert",
    "load_expert",
    "make_expert_policy",
    "make_safety_expert",
    "save_expert",
]
