"""Training loops built from the library's components."""
from torchrl_qvirl.trainers.reward_fit import fit_reward_network
from torchrl_qvirl.trainers.tabular import TabularFit, fit_tabular_qvirl, state_prior, tied_state_prior_covariance

__all__ = ["TabularFit", "fit_reward_network", "fit_tabular_qvirl", "state_prior", "tied_state_prior_covariance"]
