"""Flax modules of the PreCo model (paper Section 4, Appendix D Fig. 11).

Notation: ``H = preco_hidden_size``; the recurrent state is an LSTM carry ``(c, h)`` of two
``[H]`` vectors; ``D`` sensors, ``A`` actions, ``K`` mixture components.

* ``MLP(depth, hidden_size, out_size)``: ``depth`` hidden layers ``Dense(hidden_size)`` +
  activation, then the output layer ``Dense(out_size)`` (followed by the activation when
  ``activate_output``). Depth 0 is thus a single linear transform, as in Fig. 11.
* ``PreCoNet``: control and sensor embedding MLPs (activated outputs), the predictor and
  corrector single-layer LSTM cores, and three decoder heads (means, stddevs, mixture
  logits), each an MLP from the LSTM output ``h`` to ``[D, K]``.

Everything here works in normalised units (inputs already standardised); the model
factory in ``preco.py`` owns the normalisation and the flat state layout.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from preco_jax.config import PreCoConfig

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "elu": nn.elu,
    "tanh": jnp.tanh,
    "gelu": nn.gelu,
    "swish": nn.swish,
}


class MLP(nn.Module):
    """``depth`` hidden layers of ``hidden_size`` then a ``Dense(out_size)`` output layer."""

    depth: int
    hidden_size: int
    out_size: int
    activation: str = "relu"
    activate_output: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for i in range(self.depth):
            x = act(nn.Dense(self.hidden_size, name=f"hidden_{i}")(x))
        x = nn.Dense(self.out_size, name="out")(x)
        return act(x) if self.activate_output else x


class PreCoNet(nn.Module):
    """Embeddings, predictor/corrector LSTM cores and MDN heads; unbatched, normalised units.

    ``config`` gives the layer sizes (``PreCoConfig`` fields of the paper's names), the
    observation size D, the number of components K, ``min_stddev`` and the activation.
    """

    config: PreCoConfig

    def setup(self):
        c = self.config
        d, k = c.observation_size, c.likelihood_num_components
        self.control_embed = MLP(
            c.control_embed_depth,
            c.control_embed_hidden_size,
            c.control_embed_size,
            c.activation,
            activate_output=True,
        )
        self.sensor_embed = MLP(
            c.sensor_embed_depth,
            c.sensor_embed_hidden_size,
            c.sensor_embed_size,
            c.activation,
            activate_output=True,
        )
        self.predictor = nn.OptimizedLSTMCell(c.preco_hidden_size)
        self.corrector = nn.OptimizedLSTMCell(c.preco_hidden_size)
        self.mean_head = MLP(c.mean_depth, c.mean_hidden_size, d * k, c.activation)
        self.stddev_head = MLP(c.stddev_depth, c.stddev_hidden_size, d * k, c.activation)
        self.mixture_head = MLP(
            c.likelihood_mixture_depth, c.likelihood_mixture_hidden_size, d * k, c.activation
        )

    def predict(self, carry: tuple[jax.Array, jax.Array], u: jax.Array):
        """Pred: one predictor LSTM step on the embedded (normalised) action ``u: [A]``."""
        return self.predict_embedded(carry, self.control_embed(u))

    def correct(self, carry: tuple[jax.Array, jax.Array], x: jax.Array):
        """Cor: one corrector LSTM step on the embedded (normalised) observation ``x: [D]``."""
        return self.correct_embedded(carry, self.sensor_embed(x))

    # The embeddings apart from the LSTM steps: a sequence's inputs are embedded in one
    # batched call before a scan, which then holds only the recurrent work.
    def embed_control(self, u: jax.Array) -> jax.Array:
        """Normalised actions ``[..., A]`` -> ``[..., control_embed_size]``."""
        return self.control_embed(u)

    def embed_sensor(self, x: jax.Array) -> jax.Array:
        """Normalised observations ``[..., D]`` -> ``[..., sensor_embed_size]``."""
        return self.sensor_embed(x)

    def predict_embedded(self, carry: tuple[jax.Array, jax.Array], e: jax.Array):
        new_carry, _ = self.predictor(carry, e)
        return new_carry

    def correct_embedded(self, carry: tuple[jax.Array, jax.Array], e: jax.Array):
        new_carry, _ = self.corrector(carry, e)
        return new_carry

    def decode(self, h: jax.Array):
        """Dec: LSTM output ``h: [H]`` -> normalised ``(logits, means, stddevs)``, each ``[D, K]``."""
        shape = (self.config.observation_size, self.config.likelihood_num_components)
        means = self.mean_head(h).reshape(shape)
        stddevs = nn.softplus(self.stddev_head(h).reshape(shape)) + self.config.min_stddev
        logits = self.mixture_head(h).reshape(shape)
        return logits, means, stddevs

    def __call__(self, carry, u, x):
        """Touches every submodule (used by ``init``)."""
        carry = self.predict(carry, u)
        carry = self.correct(carry, x)
        return self.decode(carry[1])
