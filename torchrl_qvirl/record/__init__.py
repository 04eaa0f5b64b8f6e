"""Plots and reports of posteriors and evaluation results."""
from torchrl_qvirl.record.plots import plot_gridworld_posterior

__all__ = ["plot_gridworld_posterior"]
