"""``topology_features``: one entry point over the exact implementations.

``impl="xla"`` runs :func:`gauss.topology_features_xla`. ``impl="kernel"`` runs the Pallas GPU
kernel (:mod:`tamarl_jax.topology.kernel`) for the forward pass, with the XLA pass's gradient
through a ``custom_vjp`` so that it stays differentiable. Both give the same numbers up to float
rounding (tested through Pallas' CPU interpreter here; on an H100 and an H200, kernel v5: max
difference 2.2e-6 over all outputs of 16k random ten-arm scenes, 1.0e-5 on degenerate and
helically wound ones, where linking reaches 2.7; ``benchmarks/topology.py --hard-cases``).

Under ``vmap`` the kernel call folds the mapped axes into its own batch (:func:`_lane_batched`),
so a kernel called per environment inside the env's ``vmap`` is still one launch over every
environment.

``impl="auto"`` picks the kernel on a GPU backend and XLA elsewhere: on one H200 (jax 0.11.2) the
kernel path took 0.846 ms per call against XLA's 2.71 ms for 10 arms x 12 segments x 16k
environments, 0.174 against 0.524 ms for 4 arms (calls queued back to back; kernel v5,
benchmarks/RESULTS.md). It was compiled by Triton only with jax 0.11.2, the
device's version; the project pins 0.10.2, whose Pallas front end the interpreter tests exercise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tamarl_jax.topology.gauss import TopologyFeatures, topology_features_xla
from tamarl_jax.topology.kernel import topology_features_kernel

IMPLS = ("auto", "xla", "kernel", "interpret")


def _lane_batched(interpret: bool):
    """The kernel as a function whose ``vmap`` folds the mapped axis into the kernel's own batch.

    Without this rule, ``vmap`` of a ``pallas_call`` adds a grid axis per mapped element: a kernel
    called per environment inside the env's ``vmap`` then filled 1 of its 128 vector lanes with
    work (the `complex` safety filter took 66 ms per step on an H200, against 1.4 ms for the same
    pass batched). Here every level of ``vmap`` (seeds, environments) becomes leading batch axes of
    one kernel launch.
    """

    @jax.custom_batching.custom_vmap
    def run(centerlines, mask):
        return topology_features_kernel(centerlines, mask, interpret=interpret)

    @run.def_vmap
    def _rule(axis_size, in_batched, centerlines, mask):
        c_b, m_b = in_batched
        if not c_b:
            centerlines = jnp.broadcast_to(centerlines, (axis_size,) + centerlines.shape)
        if not m_b:
            mask = jnp.broadcast_to(mask, (axis_size,) + mask.shape)
        out = run(centerlines, mask)  # through `run` again, so that nested vmaps fold as well
        return out, jax.tree.map(lambda _: True, out)

    return run


_KERNEL = {False: _lane_batched(False), True: _lane_batched(True)}


@jax.custom_vjp
def _kernel_with_xla_grad(centerlines, mask):
    return _KERNEL[False](centerlines, mask)


def _fwd(centerlines, mask):
    return _KERNEL[False](centerlines, mask), (centerlines, mask)


def _bwd(res, g):
    centerlines, mask = res
    _, vjp = jax.vjp(lambda c: topology_features_xla(c, mask), centerlines)
    return vjp(g)[0], None


_kernel_with_xla_grad.defvjp(_fwd, _bwd)


def topology_features(centerlines, mask=None, impl: str = "auto") -> TopologyFeatures:
    """Pairwise linking [..., N, N], per-arm writhe [..., N] and clearance [..., N, N] of
    centerlines [..., N, S+1, 3] (see :class:`TopologyFeatures`), in one fused pass.

    ``mask`` [..., N, S] marks valid segments (arms with fewer segments padded to S); padding
    contributes exactly 0. ``impl``: ``"auto"`` (the kernel on a GPU, XLA elsewhere; see the module
    docstring), ``"xla"``, ``"kernel"`` (GPU only) or ``"interpret"`` (the kernel through Pallas'
    CPU interpreter: slow, for tests).
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        impl = "kernel" if jax.default_backend() == "gpu" else "xla"
    if impl == "xla":
        return topology_features_xla(centerlines, mask)
    if mask is None:
        mask = jnp.ones(jnp.shape(centerlines)[:-2] + (jnp.shape(centerlines)[-2] - 1,), bool)
    mask = jnp.broadcast_to(jnp.asarray(mask, bool), jnp.shape(centerlines)[:-2] + jnp.shape(mask)[-1:])
    if impl == "interpret":
        return _KERNEL[True](centerlines, mask)
    return _kernel_with_xla_grad(centerlines, mask)
