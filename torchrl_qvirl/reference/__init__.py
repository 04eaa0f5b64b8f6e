"""MCMC reference posteriors (the paper's ValueWalk role, sampled here with Pyro NUTS)."""

from torchrl_qvirl.reference.mcmc import (
    combine_chains,
    compare_to_reference,
    nuts_reward_posterior,
    posterior_summary,
    reward_at_mean_greedy,
)

__all__ = [
    "nuts_reward_posterior",
    "posterior_summary",
    "reward_at_mean_greedy",
    "compare_to_reference",
    "combine_chains",
]
