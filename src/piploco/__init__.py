"""piploco: PIP-Loco (proprioceptive infinite-horizon planning for quadruped locomotion) in JAX."""

__version__ = "0.1.0"
