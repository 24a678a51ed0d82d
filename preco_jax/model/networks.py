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

    Attributes are the ``PreCoConfig`` fields of the same names (the factory passes them).
    """

    control_embed_depth: int
    control_embed_hidden_size: int
    control_embed_size: int
    sensor_embed_depth: int
    sensor_embed_hidden_size: int
    sensor_embed_size: int
    preco_hidden_size: int
    mean_depth: int
    mean_hidden_size: int
    stddev_depth: int
    stddev_hidden_size: int
    likelihood_mixture_depth: int
    likelihood_mixture_hidden_size: int
    likelihood_num_components: int
    observation_size: int
    min_stddev: float
    activation: str

    def setup(self):
        d, k = self.observation_size, self.likelihood_num_components
        self.control_embed = MLP(
            self.control_embed_depth,
            self.control_embed_hidden_size,
            self.control_embed_size,
            self.activation,
            activate_output=True,
        )
        self.sensor_embed = MLP(
            self.sensor_embed_depth,
            self.sensor_embed_hidden_size,
            self.sensor_embed_size,
            self.activation,
            activate_output=True,
        )
        self.predictor = nn.OptimizedLSTMCell(self.preco_hidden_size)
        self.corrector = nn.OptimizedLSTMCell(self.preco_hidden_size)
        self.mean_head = MLP(self.mean_depth, self.mean_hidden_size, d * k, self.activation)
        self.stddev_head = MLP(self.stddev_depth, self.stddev_hidden_size, d * k, self.activation)
        self.mixture_head = MLP(
            self.likelihood_mixture_depth,
            self.likelihood_mixture_hidden_size,
            d * k,
            self.activation,
        )

    def predict(self, carry: tuple[jax.Array, jax.Array], u: jax.Array):
        """Pred: one predictor LSTM step on the embedded (normalised) action ``u: [A]``."""
        new_carry, _ = self.predictor(carry, self.control_embed(u))
        return new_carry

    def correct(self, carry: tuple[jax.Array, jax.Array], x: jax.Array):
        """Cor: one corrector LSTM step on the embedded (normalised) observation ``x: [D]``."""
        new_carry, _ = self.corrector(carry, self.sensor_embed(x))
        return new_carry

    def decode(self, h: jax.Array):
        """Dec: LSTM output ``h: [H]`` -> normalised ``(logits, means, stddevs)``, each ``[D, K]``."""
        shape = (self.observation_size, self.likelihood_num_components)
        means = self.mean_head(h).reshape(shape)
        stddevs = nn.softplus(self.stddev_head(h).reshape(shape)) + self.min_stddev
        logits = self.mixture_head(h).reshape(shape)
        return logits, means, stddevs

    def __call__(self, carry, u, x):
        """Touches every submodule (used by ``init``)."""
        carry = self.predict(carry, u)
        carry = self.correct(carry, x)
        return self.decode(carry[1])
