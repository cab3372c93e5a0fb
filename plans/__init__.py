"""The shipped test plans (TOML), installed as the package data ``sysid.plans``; load them by name
with ``sysid.model.plans.load_plan``."""
