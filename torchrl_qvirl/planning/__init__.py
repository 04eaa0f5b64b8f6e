"""Planning algorithms on known dynamics (value and policy iteration); not environments."""
from torchrl_qvirl.planning.tabular import boltzmann_log_likelihood, greedy_policy, optimal_q, value_iteration, value_iteration_num_iters

__all__ = ["boltzmann_log_likelihood", "greedy_policy", "optimal_q", "value_iteration", "value_iteration_num_iters"]
