"""The outlet refit's QR under `vmap` inside a program on every CPU device (the gsa
hang of 2026-12-22): jaxlib 0.10's batched LAPACK kernels fan out over XLA's thread
pool and wait for it, which deadlocks when every pool thread runs such a program;
`cte_jax.poles._qr` maps the matrices one LAPACK call each, and
`cte_jax.poles._solve_upper` does the same for the triangular solve (the 2-chain NUTS
gradient hang, in `lapack_dtrsm_ffi`)."""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cte_jax.poles import _qr, _solve_upper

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

    g = jax.jit(jax.grad(f))(1.3)
    h = 1e-6
    fj = jax.jit(f)
    assert g == pytest.approx((fj(1.3 + h) - fj(1.3 - h)) / (2 * h), rel=1e-6)
    gv = jax.jit(jax.vmap(jax.grad(f)))(jnp.asarray([1.3, 0.7]))
    assert float(gv[0]) == pytest.approx(float(g), rel=1e-12)


# The gradient hang's pattern: several independent vmapped triangular solves in one
# program, batched again over chains, differentiated (the transpose is another solve).
# With `jax.scipy.linalg.solve_triangular` in place of `_solve_upper` this program hung
# on every try here (one CPU device, killed after 20 s); with it, it runs in ~5 s.
_CHILD_TRSM = """
import jax
import numpy as np
import jax.numpy as jnp
import cte_jax  # noqa: F401
from cte_jax.poles import _solve_upper
def f(r, b):
    out = 0.0
    for k in range(8):
        x = jax.vmap(jax.vmap(_solve_upper), in_axes=(None, 0))(r * (1 + 0.01 * k), b * k)
        out = out + jnp.sum(jnp.sin(x))
    return out
g = jax.jit(jax.vmap(jax.grad(f, argnums=1), in_axes=(None, 0)))
rng = np.random.default_rng(0)
r = jnp.asarray(np.triu(rng.random((60, 30, 30))) + 5 * np.eye(30))
b = jnp.asarray(rng.random((2, 2, 60, 30)))
for i in range(2):
    y = jax.block_until_ready(g(r, b + i))
print("done", bool(np.isfinite(np.asarray(y)).all()))
"""


def test_vmapped_triangular_solve_gradients_do_not_hang():
    try:
        r = subprocess.run([sys.executable, "-c", _CHILD_TRSM], capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    except subprocess.TimeoutExpired:
        pytest.fail("the vmapped triangular-solve gradient hung (LAPACK fan-out deadlock)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "done True"


def test_solve_upper_equals_lapack_bit_for_bit_and_differentiates():
    rng = np.random.default_rng(2)
    r = jnp.asarray(np.triu(rng.random((4, 7, 7))) + 3 * np.eye(7))
    b = jnp.asarray(rng.random((4, 7)))
    ref = [jax.scipy.linalg.solve_triangular(r[i], b[i], lower=False) for i in range(4)]
    ref = np.stack([np.asarray(x) for x in ref])
    assert np.array_equal(np.asarray(jax.jit(_solve_upper)(r[1], b[1])), ref[1])
    assert np.array_equal(np.asarray(jax.jit(jax.vmap(_solve_upper))(r, b)), ref)
    both = jax.vmap(_solve_upper, in_axes=(None, 0))(r[0], b)  # only the right side batched
    solo = [np.asarray(jax.scipy.linalg.solve_triangular(r[0], bi, lower=False)) for bi in b]
    assert np.array_equal(np.asarray(both), np.stack(solo))
    assert np.allclose(np.asarray(r[2] @ ref[2]), np.asarray(b[2]), atol=1e-13)

    # Derivatives in both arguments, forward and reverse, against central differences.
    w = jnp.asarray(rng.random(7))

    def f(s):
        return w @ _solve_upper(r[0] + s * jnp.triu(r[1]), b[0] * (1 + s))

    h = 1e-6
    fj, gj = jax.jit(f), jax.jit(jax.grad(f))
    fd = (fj(h) - fj(-h)) / (2 * h)
    assert float(gj(0.0)) == pytest.approx(float(fd), rel=1e-6)
    tangent = jax.jit(lambda s: jax.jvp(f, (s,), (1.0,))[1])(0.0)
    assert float(tangent) == pytest.approx(float(fd), rel=1e-6)
    gv = jax.jit(jax.vmap(jax.grad(f)))(jnp.asarray([0.0, 0.0]))
    assert float(gv[1]) == pytest.approx(float(gj(0.0)), rel=1e-12)
