"""Small MLPs for actors and critics, configurable along the axes that decide results.

Furuta et al. (NeurIPS 2021) show that activation (ReLU / ELU / tanh), layer normalisation, width and
the initial scale of the output layer change what an actor-critic learns; MAPPO (Yu et al. 2022) uses
orthogonal initialisation with a small policy-output gain. All of that is a field here, not a
subclass.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "elu": nn.elu}


class MLP(nn.Module):
    """``hidden`` dense layers (activation, optional LayerNorm before it), then a linear output of
    ``out`` units initialised orthogonally with gain ``out_scale``."""

    hidden: Sequence[int]
    out: int
    activation: str = "tanh"
    layer_norm: bool = False
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = nn.Dense(width, kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = act(x)
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


def select_by_type(per_type: list[jnp.ndarray], agent_type: np.ndarray) -> jnp.ndarray:
    """Outputs computed by every arm type's network for all agents ``[A] x [..., N, K]`` -> each
    agent's own type's output ``[..., N, K]`` (parameter sharing within an arm type)."""
    stacked = jnp.stack(per_type, axis=0)  # [A, ..., N, K]
    onehot = jnp.asarray(np.eye(len(per_type), dtype=np.float32)[agent_type])  # [N, A]
    return jnp.einsum("a...nk,na->...nk", stacked, onehot)
