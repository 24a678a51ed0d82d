"""preco-jax: Learning Awareness Models (Amos et al., ICLR 2018) in JAX."""
