"""Above the estimators: the Cramer-Rao bound, method comparison, Monte Carlo."""
