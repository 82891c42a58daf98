"""Small test helpers: open-loop integration with the package's own integrator."""

import jax
import jax.numpy as jnp

from ehra.plant import PlantInput
from ehra.sim.integrators import integrate


def open_loop(plant, rig, x0, u_of_k, n_steps, dt=None, substeps=None, tl=0.0):
    """Integrate ``plant`` for ``n_steps`` control periods with ``u_of_k(k)`` held.

    Returns the states at every sample, shape (n_steps + 1, n_x)."""
    dt = float(rig.control.sample_time) if dt is None else dt
    substeps = rig.control.substeps if substeps is None else substeps

    @jax.jit
    def go(x0):
        def body(x, k):
            u = PlantInput(u_of_k(k), tl, 1.0)
            xn = integrate(plant.rhs, k * dt, x, u, rig, dt, substeps)
            return xn, xn

        _, xs = jax.lax.scan(body, x0, jnp.arange(n_steps))
        return jnp.concatenate([x0[None], xs])

    return go(jnp.asarray(x0, float))
