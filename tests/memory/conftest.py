"""Fixtures of the memory tests: a small encoder, synthetic episodes and their demo file (defined in
memhelpers.py, which also holds the plain helpers the tests import)."""

from memhelpers import episode_file, episodes, small_encoder

__all__ = ["episode_file", "episodes", "small_encoder"]
