"""Active data collection (paper Section 6.3): collection, learning and evaluation of models."""
