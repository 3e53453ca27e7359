"""Simulation engines behind :func:`formatrix.simulate` (``engine=...``) and
:func:`formatrix.simulate_batch`.

* ``"numpy"`` (always installed) lives in :mod:`formatrix.simulation`: scipy's integrators
  over the vectorised closed loop of :mod:`formatrix.closedloop`.
* ``"jax"`` (:mod:`formatrix.engines.jax_engine`, the optional extra ``formatrix[jax]``):
  the same closed loops compiled with ``jax.jit`` and integrated with diffrax, ``jax.vmap``
  over the runs of a batch, on a GPU when JAX finds one.

An engine module provides ``simulate(problem, progress=None) -> Result``; batched engines
also provide ``simulate_many``.
"""

__all__ = ["available"]


def available() -> list[str]:
    """The engines that can run here (``"numpy"`` always; ``"jax"`` when JAX and diffrax import).

    >>> "numpy" in available()
    True
    """
    import importlib.util

    out = ["numpy"]
    try:
        import jax  # noqa: F401
    except ImportError:
        return out
    # diffrax installed, not imported (0.3-0.45 s of CPU): the engine imports it at its first diffrax run
    if importlib.util.find_spec("diffrax") is not None:
        out.append("jax")
    return out
