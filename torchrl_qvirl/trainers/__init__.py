"""Training loops built from the library's components: the one loop (:class:`TrainingLoop`), its update
step and optimiser, the online apprentice collection, and the fits that run in it."""
from torchrl_qvirl.trainers.held_out import HeldOutSelection
from torchrl_qvirl.trainers.loop import TrainingLoop
from torchrl_qvirl.trainers.online import ApprenticeCollector
from torchrl_qvirl.trainers.reward_fit import fit_reward_network
from torchrl_qvirl.trainers.tabular import TabularFit, fit_tabular_qvirl, state_prior, tied_state_prior_covariance
from torchrl_qvirl.trainers.update import make_optimizer, make_update

__all__ = ["ApprenticeCollector", "HeldOutSelection", "TabularFit", "TrainingLoop", "fit_reward_network", "fit_tabular_qvirl",
           "make_optimizer", "make_update", "state_prior", "tied_state_prior_covariance"]
