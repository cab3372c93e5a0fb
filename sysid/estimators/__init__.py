"""Estimators of the SIMU parameters. Each depends on models, measurement and data only."""
