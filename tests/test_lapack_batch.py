"""The outlet refit's QR under `vmap` inside a program on every CPU device (the gsa
hang of 2026-12-22): jaxlib 0.10's batched LAPACK kernels fan out over XLA's thread
pool and wait for it, which deadlocks when every pool thread runs such a program;
`cte_jax.poles._qr` maps the matrices one LAPACK call each."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax.poles import _qr

# Without the batching rule (plain jnp.linalg.qr) this program hung on every try here
# (2 CPU devices, 50 QRs of 2000 × 30 per device per iteration; killed after 60 s).
_CHILD = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec as P
import cte_jax  # noqa: F401
from cte_jax.poles import _qr
mesh = Mesh(np.array(jax.devices()), ("b",))
def member(x):
    def body(i, acc):
        q, r = jax.vmap(_qr)(acc + jnp.eye(*acc.shape[-2:]))
        return acc + 1e-3 * q
    return jax.lax.fori_loop(0, 3, body, x)
f = jax.jit(jax.shard_map(member, mesh=mesh, in_specs=P("b"), out_specs=P("b")))
y = f(jnp.asarray(np.random.default_rng(0).random((100, 2000, 30)))).block_until_ready()
print("done", bool(np.isfinite(np.asarray(y)).all()))
"""


def test_batched_qr_on_every_cpu_device_does_not_hang():
    try:
        r = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    except subprocess.TimeoutExpired:
        pytest.fail("the sharded, vmapped QR hung (jaxlib's LAPACK fan-out deadlock)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "done True"


def test_qr_equals_lapack_under_jit_and_vmap_bit_for_bit():
    a = jnp.asarray(np.random.default_rng(1).random((5, 40, 6)))
    q_ref, r_ref = jnp.linalg.qr(a)  # the batched kernel
    q, r = jax.jit(jax.vmap(_qr))(a)
    assert np.array_equal(np.asarray(q), np.asarray(q_ref))
    assert np.array_equal(np.asarray(r), np.asarray(r_ref))
    q2, r2 = jax.vmap(jax.vmap(_qr))(a.reshape(5, 1, 40, 6))  # nested batching
    assert np.array_equal(np.asarray(q2[:, 0]), np.asarray(q_ref))
    q1, r1 = _qr(a[0])
    assert np.allclose(np.asarray(q1 @ r1), np.asarray(a[0]), atol=1e-13)


def test_fit_residues_differentiates_through_the_mapped_qr():
    from cte_jax.poles import fit_residues

    n = 64
    poles = jnp.asarray([0.5, 0.8, 0.3 + 0.4j, 0.3 - 0.4j])
    jh = np.arange(n // 2 + 1)
    z = np.exp(2j * np.pi * jh / n)
    y0 = 1.0 / (1.0 - 0.6 / z) + 0.2

    def f(s):
        d, c = fit_residues(jnp.asarray(y0) * s, poles, n, n_real=2)
        return d + jnp.sum(jnp.abs(c) ** 2)

    g = jax.grad(f)(1.3)
    h = 1e-6
    assert g == pytest.approx((f(1.3 + h) - f(1.3 - h)) / (2 * h), rel=1e-6)
    gv = jax.vmap(jax.grad(f))(jnp.asarray([1.3, 0.7]))
    assert float(gv[0]) == pytest.approx(float(g), rel=1e-12)
