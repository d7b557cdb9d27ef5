"""Adaptive sweeps: a Bayesian posterior of the band model and a planner that picks each batch."""
