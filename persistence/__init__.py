"""Survival priors, persistence filters and prior sources."""
