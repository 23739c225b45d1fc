"""``topology_features``: one entry point over the exact implementations.

``impl="xla"`` runs :func:`gauss.topology_features_xla`. ``impl="kernel"`` runs the Pallas GPU
kernel (:mod:`tamarl_jax.topology.kernel`) for the forward pass, with the XLA pass's gradient
through a ``custom_vjp`` so that it stays differentiable. Both give the same numbers up to float
rounding (tested through Pallas' CPU interpreter here, and on an H100: max difference 1.2e-7 in
linking, 3e-8 in writhe, 0 in clearance over 1000 ten-arm scenes).

``impl="auto"`` picks the kernel on a GPU backend and XLA elsewhere: on one H100 (jax 0.11.2) the
kernel took 1.60 ms against XLA's 3.52 ms for 10 arms x 12 segments x 16k environments, 0.52 against
0.72 ms for 4 arms (benchmarks/RESULTS.md). It was compiled by Triton only with jax 0.11.2, the
device's version; the project pins 0.10.2, whose Pallas front end the interpreter tests exercise.
"""

from __future__ import annotations

import jax

from tamarl_jax.topology.gauss import TopologyFeatures, topology_features_xla
from tamarl_jax.topology.kernel import topology_features_kernel

IMPLS = ("auto", "xla", "kernel", "interpret")


@jax.custom_vjp
def _kernel_with_xla_grad(centerlines, mask):
    return topology_features_kernel(centerlines, mask)


def _fwd(centerlines, mask):
    return topology_features_kernel(centerlines, mask), (centerlines, mask)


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
    if impl == "interpret":
        return topology_features_kernel(centerlines, mask, interpret=True)
    if mask is None:
        mask = jax.numpy.ones(
            jax.numpy.shape(centerlines)[:-2] + (jax.numpy.shape(centerlines)[-2] - 1,), bool
        )
    return _kernel_with_xla_grad(centerlines, mask)
