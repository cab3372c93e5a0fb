"""Every rerun call: the run logger, its blueprint, and reading logs back for review."""
