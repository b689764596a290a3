"""Plots of trajectories."""

from jaxmotion.viz.plot import plot_trajectory

__all__ = ["plot_trajectory"]
