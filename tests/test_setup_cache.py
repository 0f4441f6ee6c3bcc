"""The persistent structured-tree cache (`cte_jax.setup_cache`): exact round trip,
complete keys, damaged entries, traced inputs, and the command line's switches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax.tree
from cte_jax import cli, setup_cache
from cte_jax.conventions import COLEBANK2021
from cte_jax.inflow import Inflow
from cte_jax.model import tree_outlet
from cte_jax.network import Network

K = 1024
PERIOD = 0.85


def _net() -> Network:
    return Network.build([3.0, 2.0, 2.0, 1.5, 1.5, 1.5, 1.5], [1.0, 0.7, 0.7, 0.3, 0.3, 0.25, 0.3],
                         [[1, 2], [3, 4], [5, 6], [], [], [], []], points_per_cm=4)


def _inflow() -> Inflow:
    t = np.arange(128) * PERIOD / 128
    return Inflow.from_samples(60.0 + 40.0 * np.sin(2 * np.pi * t / PERIOD) ** 3, PERIOD)


def _outlet(**kw):
    return tree_outlet(_net(), inflow=_inflow(), steps_per_period=K, convention=COLEBANK2021, **kw)


def _leaves(out) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(out)]


def _same(a, b) -> bool:
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(
        x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y) for x, y in zip(la, lb)
    )


@pytest.fixture
def cache(tmp_path):
    d = setup_cache.set_tree_cache(tmp_path / "trees")
    yield d
    setup_cache.set_tree_cache(None)


def _forbid_tree_work(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the tree impedance was computed although the entry is cached")

    monkeypatch.setattr(cte_jax.tree, "root_impedance", boom)
    monkeypatch.setattr(cte_jax.tree, "admittance_kernel", boom)


@pytest.mark.parametrize("kind", ["fast", "exact"])
def test_second_build_reads_the_entry_bit_for_bit(cache, monkeypatch, kind):
    setup_cache.set_tree_cache(None)
    plain = _outlet(kind=kind)
    setup_cache.set_tree_cache(cache)
    first = _outlet(kind=kind)
    assert len(list(cache.glob("*.npz"))) == 1 and not list(cache.glob(".*tmp"))
    with monkeypatch.context() as m:
        _forbid_tree_work(m)
        second = _outlet(kind=kind)
    assert type(second) is type(plain) and _same(plain, first) and _same(plain, second)


def test_every_input_is_in_the_key(cache, monkeypatch):
    base = _outlet()
    variants = [dict(z_trm=2.0e5), dict(k_sa=(2.5e7, -15.0, 8.1e5)), dict(alpha=0.9),
                dict(n_complex=12), dict(n_corrected=8)]
    for i, kw in enumerate(variants):
        out = _outlet(**kw)
        assert len(list(cache.glob("*.npz"))) == i + 2, kw
        setup_cache.set_tree_cache(None)
        assert _same(out, _outlet(**kw)), kw  # the entry holds this input's own result
        setup_cache.set_tree_cache(cache)
        assert not _same(out, base), kw
    # a different convention or step count is another entry too
    tree_outlet(_net(), inflow=_inflow(), steps_per_period=2 * K, convention=COLEBANK2021)
    tree_outlet(_net(), inflow=_inflow(), steps_per_period=K)
    assert len(list(cache.glob("*.npz"))) == len(variants) + 3


def test_damaged_entry_is_recomputed_and_replaced(cache):
    good = _outlet()
    (entry,) = cache.glob("*.npz")
    entry.write_bytes(b"not an npz file")
    again = _outlet()
    assert _same(good, again)
    assert setup_cache.load(entry.stem) is not None  # rewritten whole


def test_traced_parameters_bypass_the_cache(cache):
    poles = np.asarray(_outlet().poles)
    n0 = len(list(cache.glob("*.npz")))
    net, inflow = _net(), _inflow()

    @jax.jit
    def direct_sum(z):
        out = tree_outlet(net, inflow=inflow, steps_per_period=K, convention=COLEBANK2021,
                          z_trm=z, poles=poles)
        return jnp.sum(out.direct)

    val = direct_sum(1.0e5)
    assert np.isfinite(float(val)) and len(list(cache.glob("*.npz"))) == n0


def test_unwritable_directory_leaves_it_off(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert setup_cache.set_tree_cache(blocker / "trees") is None
    assert setup_cache.tree_cache_dir() is None
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("cte-jax: warning: tree cache off")
    assert _same(_outlet(), _outlet())


def test_command_line_switches(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    try:
        assert cli.enable_tree_cache() is None  # tests/conftest.py: caches off
        assert not (tmp_path / "cte-jax").exists()
        monkeypatch.delenv(cli.NO_CACHE_ENV)
        assert cli.enable_tree_cache(disabled=True) is None  # --no-compile-cache
        assert not (tmp_path / "cte-jax").exists()
        assert cli.enable_tree_cache() == tmp_path / "cte-jax" / "trees"
        assert setup_cache.tree_cache_dir() == tmp_path / "cte-jax" / "trees"
    finally:
        setup_cache.set_tree_cache(None)


def test_the_directory_is_bounded_least_recently_used_first(tmp_path):
    import os
    import time

    d = setup_cache.set_tree_cache(tmp_path / "trees", max_bytes=400_000)
    try:
        blob = {"x": np.zeros(10_000)}  # ~80 kB per entry
        t0 = time.time() - 100
        for i in range(4):
            setup_cache.store(f"e{i}", blob)
            os.utime(d / f"e{i}.npz", (t0 + i, t0 + i))  # written in this order
        assert setup_cache.load("e0") is not None  # read: now the most recent
        for i in range(4, 7):
            setup_cache.store(f"e{i}", blob)
            os.utime(d / f"e{i}.npz", (t0 + 10 + i, t0 + 10 + i))
        left = sorted(f.stem for f in d.glob("*.npz"))
        total = sum(f.stat().st_size for f in d.glob("*.npz"))
        assert total <= 400_000 and "e6" in left and "e0" in left, left
        assert "e1" not in left and "e2" not in left, left  # the oldest unread went first
        # a temporary file of a writer killed long ago is swept, a fresh one is not
        stale, fresh = d / ".e9.abc.npz.tmp", d / ".e8.def.npz.tmp"
        stale.write_bytes(b"x")
        fresh.write_bytes(b"x")
        os.utime(stale, (t0 - 7200, t0 - 7200))
        for i in range(7, 10):
            setup_cache.store(f"e{i}", blob)
        assert not stale.exists() and fresh.exists()
    finally:
        setup_cache.set_tree_cache(None)


# --- the traced-program cache (jax.export) ------------------------------------------


def test_fingerprint_is_exact_and_refuses_opaque_values():
    import hashlib

    import equinox as eqx

    def fp(x):
        h = hashlib.sha256()
        setup_cache._fingerprint(h, x)
        return h.hexdigest()

    class M(eqx.Module):
        a: jax.Array
        tag: str = eqx.field(static=True)

    base = M(jnp.arange(3.0), "x")
    assert fp(base) == fp(M(jnp.arange(3.0), "x"))
    assert fp(base) != fp(M(jnp.arange(3.0).at[2].set(2.0 + 1e-15), "x"))  # one ulp-ish
    assert fp(base) != fp(M(jnp.arange(3.0), "y"))  # a static field
    assert fp(base) != fp(M(jnp.arange(3.0, dtype=jnp.float32), "x"))  # the dtype
    assert fp((1, 2.0)) != fp([1, 2.0]) and fp(1) != fp(1.0)
    with pytest.raises(setup_cache.Unfingerprintable):
        fp({"f": lambda t: t})
    assert setup_cache.exported_program("x", lambda t: t, (jnp.ones(2),), lambda: 0) is None


@pytest.mark.slow  # five compilations of a forward-mode Jacobian (~70 s); in CI's slow command
def test_sensitivity_jacobian_reads_its_traced_program_back(cache, monkeypatch):
    from test_sensitivity import FAST, lesion_model

    from cte_jax import sensitivity as S

    model = lesion_model()
    ps = S.parameter_set(model, ("severity", "k_perm"))
    setup_cache.set_tree_cache(None)
    plain = S.SensitivityProblem(ps, FAST).jacobian(mode="fwd")
    setup_cache.set_tree_cache(cache)
    first = S.SensitivityProblem(ps, FAST).jacobian(mode="fwd")
    (entry,) = cache.glob("program-jacobian-fwd-*.npz")
    with monkeypatch.context() as m:  # a hit neither traces nor exports
        def boom(*a, **k):
            raise AssertionError("exported again although the program is cached")

        m.setattr(jax.export, "export", boom)
        second = S.SensitivityProblem(ps, FAST).jacobian(mode="fwd")
    for r in (first, second):
        assert np.array_equal(r.jacobian, plain.jacobian) and np.array_equal(r.values, plain.values)
    # another point of the same problem is the same program; other settings are not
    S.SensitivityProblem(ps, FAST).jacobian(ps.theta0 * 1.1, mode="fwd")
    assert len(list(cache.glob("program-*.npz"))) == 1
    S.SensitivityProblem(ps, FAST.replace(samples_per_period=16)).jacobian(mode="fwd")
    assert len(list(cache.glob("program-*.npz"))) == 2
    assert entry.exists()
