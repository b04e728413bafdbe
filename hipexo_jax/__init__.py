"""hipexo_jax: population studies of hip-exoskeleton personalization in MuJoCo MJX."""

__version__ = "0.1.0"
