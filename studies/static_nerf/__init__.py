"""The static NeRF study: ``study`` (the ablation runs) and ``report``."""
