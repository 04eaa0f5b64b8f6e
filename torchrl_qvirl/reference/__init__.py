"""References our posteriors are compared with: MCMC reference posteriors (the paper's ValueWalk role,
sampled here with Pyro NUTS, :mod:`torchrl_qvirl.reference.mcmc`). The paper's own numbers are
:mod:`torchrl_qvirl.paper.tables`. The MCMC names load Pyro on first use only."""

_MCMC = ("nuts_reward_posterior", "posterior_summary", "reward_at_mean_greedy", "compare_to_reference", "combine_chains")

__all__ = list(_MCMC)


def __getattr__(name):
    if name in _MCMC:
        from torchrl_qvirl.reference import mcmc

        return getattr(mcmc, name)
    raise AttributeError(f"module 'torchrl_qvirl.reference' has no attribute {name!r}")
