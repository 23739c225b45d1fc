"""Small MLPs for actors and critics, configurable along the axes that decide results.

Furuta et al. (NeurIPS 2021) show that activation (ReLU / ELU / tanh), layer normalisation, width and
the initial scale of the output layer change what an actor-critic learns; MAPPO (Yu et al. 2022) uses
orthogonal initialisation with a small policy-output gain; off-policy actor-critics usually start
from LeCun or Glorot initialisation. All of that is a field here, not a subclass.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu}
KERNEL_INITS = ("orthogonal", "lecun", "glorot")


def kernel_initializer(kind: str, scale: float):
    """A Dense kernel initialiser whose weights have ``scale`` times the standard deviation of the
    plain scheme: orthogonal with gain ``scale``, LeCun normal or Glorot uniform with variance
    ``scale**2``."""
    if kind == "orthogonal":
        return nn.initializers.orthogonal(scale)
    if kind == "lecun":
        return nn.initializers.variance_scaling(scale**2, "fan_in", "truncated_normal")
    if kind == "glorot":
        return nn.initializers.variance_scaling(scale**2, "fan_avg", "uniform")
    raise ValueError(f"kernel_init must be one of {KERNEL_INITS}, got {kind!r}")


class MLP(nn.Module):
    """``hidden`` dense layers (activation, optional LayerNorm before it), then a linear output of
    ``out`` units. ``kernel_init`` "orthogonal" (default, MAPPO's): hidden gain sqrt(2), output gain
    ``out_scale``; "lecun" / "glorot": the plain scheme in the hidden layers, its weights scaled by
    ``out_scale`` in the output layer. Biases start at zero."""

    hidden: Sequence[int]
    out: int
    activation: str = "tanh"
    layer_norm: bool = False
    out_scale: float = 1.0
    kernel_init: str = "orthogonal"

    @nn.compact
    def __call__(self, x):
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        act = ACTIVATIONS[self.activation]
        hidden_scale = np.sqrt(2.0) if self.kernel_init == "orthogonal" else 1.0
        for width in self.hidden:
            x = nn.Dense(width, kernel_init=kernel_initializer(self.kernel_init, hidden_scale))(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = act(x)
        return nn.Dense(self.out, kernel_init=kernel_initializer(self.kernel_init, self.out_scale))(x)


def select_by_type(per_type: list[jnp.ndarray], agent_type: np.ndarray) -> jnp.ndarray:
    """Outputs computed by every arm type's network for all agents ``[A] x [..., N, K]`` -> each
    agent's own type's output ``[..., N, K]`` (parameter sharing within an arm type)."""
    stacked = jnp.stack(per_type, axis=0)  # [A, ..., N, K]
    onehot = jnp.asarray(np.eye(len(per_type), dtype=np.float32)[agent_type])  # [N, A]
    return jnp.einsum("a...nk,na->...nk", stacked, onehot)
