"""The PreCo dynamics model: mixture densities, networks, the pure model functions and the
overshooting loss. Needs only jax and flax (no MuJoCo, no orbax)."""
