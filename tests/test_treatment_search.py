"""Virtual BPA infrastructure: combinations, chunked/resumable/sharded search, ranking.

The physics is replaced by a synthetic, member-wise, jittable metric function with a
known optimum, so these tests check the machinery alone.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cte_jax.treatment as tr
from cte_jax.treatment import (
    ComboError,
    SearchError,
    combination_weights,
    lesion_combinations,
    pareto_front,
    pareto_ranks,
    rank_treatments,
    read_combos_csv,
    read_results_csv,
    run_search,
    weighted_score,
    write_combos_csv,
)
from cte_jax.treatment import combos as combos_mod

N, K = 20, 3
RNG = np.random.default_rng(20210621)
EFFECT = RNG.uniform(0.2, 1.5, N)  # mmHg of mean MPA pressure removed per treated lesion
EFFECT_R = RNG.uniform(0.0, 0.02, N)
EFFECT_KL = RNG.uniform(0.0, 0.05, N)
BASELINE = {"mpap": 22.0, "r_mpa": 0.49, "kl": 3.05}
TRACE_SHAPES: list[tuple[int, ...]] = []  # shapes metric_fn was traced with


def one_member(w):
    """Smooth metrics of one weight vector w [N]; the optimum of mpap is known."""
    e = jnp.asarray(EFFECT)
    relief = w @ e
    return {
        "mpap": BASELINE["mpap"] - relief + 0.01 * relief**2,
        "p_sys": 45.0 - 1.5 * relief,
        "r_mpa": BASELINE["r_mpa"] - w @ jnp.asarray(EFFECT_R) + 0.001 * jnp.sin(3.0 * relief),
        "kl": BASELINE["kl"] - w @ jnp.asarray(EFFECT_KL) + 0.002 * jnp.cos(2.0 * relief),
        "ffr": 0.3 + 0.6 * w * jnp.tanh(e),
        "converged": jnp.ones((), dtype=bool),
        "status": jnp.zeros((), dtype=jnp.int32),
    }


def synthetic_metrics(w):
    """Batched metric function w [B, N] -> dict of [B] / [B, N]; records its traces."""
    TRACE_SHAPES.append(tuple(w.shape))
    return jax.vmap(one_member)(w)


def failing_metrics(w):
    """As synthetic, but treatment {5, 7, 11} fails (status 3, NaN) and {0, 1, 2} has a
    non-finite KL with status 0."""
    out = synthetic_metrics(w)
    bad = (w[:, 5] * w[:, 7] * w[:, 11]) > 0.5
    nonfinite = (w[:, 0] * w[:, 1] * w[:, 2]) > 0.5
    out["status"] = jnp.where(bad, 3, out["status"]).astype(jnp.int32)
    out["mpap"] = jnp.where(bad, jnp.nan, out["mpap"])
    out["kl"] = jnp.where(nonfinite, jnp.inf, out["kl"])
    return out


@pytest.fixture(scope="module")
def weights():
    return combination_weights(lesion_combinations(N, K), N)


@pytest.fixture(scope="module")
def direct(weights):
    """Reference: one vmap over all 1140 rows at once, no chunking."""
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one_member))(jnp.asarray(weights)))


def no_temporaries(root: Path) -> bool:
    return not [p for p in root.rglob("*") if ".tmp-" in p.name]


# ---------------------------------------------------------------- combinations


def test_combinations_count_and_lexicographic_order():
    c = lesion_combinations(N, K)
    assert c.shape == (1140, 3) == (math.comb(20, 3), 3)
    rows = [tuple(r) for r in c.tolist()]
    assert rows[:3] == [(0, 1, 2), (0, 1, 3), (0, 1, 4)]
    assert rows[-1] == (17, 18, 19)
    assert rows == sorted(rows) and len(set(rows)) == len(rows)
    assert all(a < b < d for a, b, d in rows)
    assert set(rows) == set(itertools.combinations(range(N), K))
    assert lesion_combinations(5, 0).shape == (1, 0)
    w = combination_weights(c, N)
    assert w.shape == (1140, 20)
    assert np.all(w.sum(axis=1) == 3) and set(np.unique(w)) == {0.0, 1.0}
    assert np.all(np.take_along_axis(w, c, axis=1) == 1)
    np.testing.assert_array_equal(tr.weights_to_combos(w), c)
    assert tr.weights_to_combos(0.5 * w) is None
    with pytest.raises(ComboError, match="k=4"):
        lesion_combinations(3, 4)


def test_combos_csv_round_trip(tmp_path):
    c = lesion_combinations(N, K)
    path = write_combos_csv(tmp_path / "combos.csv", c, N)
    assert path.read_text().splitlines()[0] == "lesion_1,lesion_2,lesion_3"
    np.testing.assert_array_equal(read_combos_csv(path, N, K), c)
    # headerless, unsorted rows, comments: sorted within rows, row order kept
    (tmp_path / "free.csv").write_text("# my picks\n7, 3, 12\n\n0,19,4\n")
    np.testing.assert_array_equal(
        read_combos_csv(tmp_path / "free.csv", N), [[3, 7, 12], [0, 4, 19]]
    )
    assert no_temporaries(tmp_path)


@pytest.mark.parametrize(
    ("text", "k", "message"),
    [
        (
            "lesion_1,lesion_2,lesion_3\n0,1,20\n",
            3,
            r"bad\.csv:2: lesion index 20 out of range \[0, 20\)",
        ),
        ("lesion_1,lesion_2,lesion_3\n0,-1,2\n", 3, r"index -1 out of range"),
        ("0,4,4\n", 3, r"bad\.csv:1: lesion 4 appears more than once"),
        ("0,1,2\n3,4\n", None, r"bad\.csv:2: expected k=3 lesion indices, found 2"),
        ("0,1,2,3\n", 3, r"expected k=3 lesion indices, found 4"),
        ("lesion_1,lesion_2\n0,1\n", 3, r"header has 2 columns, expected k=3"),
        ("0,1,2\n1,x,3\n", 3, r"bad\.csv:2: 'x' is not an integer"),
        ("0,1,2\n2,0,1\n", 3, r"bad\.csv:2: repeats the treatment of line 1"),
        ("lesion_1,lesion_2,lesion_3\n", 3, r"no treatments"),
    ],
)
def test_combos_csv_bad_files(tmp_path, text, k, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ComboError, match=message):
        read_combos_csv(path, N, k)


def test_combos_validation_errors(tmp_path):
    with pytest.raises(ComboError, match="file not found"):
        read_combos_csv(tmp_path / "missing.csv", N)
    with pytest.raises(ComboError, match="out of range"):
        combination_weights(np.array([[0, 1, 25]]), N)
    with pytest.raises(ComboError, match="more than once"):
        write_combos_csv(tmp_path / "x.csv", np.array([[1, 1, 2]]), N)
    with pytest.raises(ComboError, match="expected k=3"):
        tr.validate_combos(np.array([[0, 1]]), N, 3)
    assert not (tmp_path / "x.csv").exists()


# ---------------------------------------------------------------------- search


def test_chunked_search_equals_direct_vmap_and_compiles_once(tmp_path, weights, direct, capsys):
    TRACE_SHAPES.clear()
    res = run_search(synthetic_metrics, weights, chunk_size=100, out_dir=tmp_path, progress=True)
    # 1140 = 11 x 100 + 40: the padded last chunk must not retrace or leak padding
    assert TRACE_SHAPES == [(100, N)]
    assert res.stats["n_chunks"] == 12 and res.stats["chunks_computed"] == 12
    assert res.ok.all() and (res.status == 0).all()
    for name in ("mpap", "p_sys", "r_mpa", "kl", "ffr", "converged"):
        assert res.metrics[name].shape == direct[name].shape
        np.testing.assert_allclose(res.metrics[name], direct[name], rtol=1e-13, atol=0)
    np.testing.assert_array_equal(res.treatments, lesion_combinations(N, K))
    # the known optimum: the three lesions with the largest effect
    best = res.treatments[np.nanargmin(res.metrics["mpap"])]
    assert set(best) == set(np.argsort(EFFECT)[-3:])
    # CSV: one row per treatment, exact round trip of the floats
    csv = read_results_csv(res.path)
    assert res.path.name == "bpa_results.csv" and len(csv["treatment"]) == 1140
    np.testing.assert_array_equal(csv["lesion_2"], res.treatments[:, 1])
    np.testing.assert_array_equal(csv["mpap"], res.metrics["mpap"])
    np.testing.assert_array_equal(csv["ffr_7"], res.metrics["ffr"][:, 7])
    assert csv["ok"].all()
    header = res.path.read_text().splitlines()[0].split(",")
    assert header[:6] == ["treatment", "lesion_1", "lesion_2", "lesion_3", "ok", "status"]
    assert no_temporaries(tmp_path)
    assert capsys.readouterr().err == ""  # no progress bar when stderr is not a terminal


def test_in_memory_search_and_fractional_weights(weights, direct):
    TRACE_SHAPES.clear()
    frac = 0.5 * weights[:37]
    res = run_search(synthetic_metrics, frac, chunk_size=16, out_dir=None)
    assert TRACE_SHAPES == [(16, N)] and res.path is None and res.treatments is None
    want = jax.vmap(one_member)(jnp.asarray(frac))
    np.testing.assert_allclose(res.metrics["kl"], want["kl"], rtol=1e-13)
    big = run_search(synthetic_metrics, weights[:5], chunk_size=4096, out_dir=None)
    assert big.stats["chunk_size"] == 5  # clipped to the number of rows
    np.testing.assert_allclose(big.metrics["mpap"], direct["mpap"][:5], rtol=1e-13)


def _crash_on_second_chunk(calls):
    def cb(x):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        return np.zeros((), np.float64)

    def fn(w):
        z = jax.pure_callback(cb, jax.ShapeDtypeStruct((), jnp.float64), w[0, 0])
        out = synthetic_metrics(w)
        out["mpap"] = out["mpap"] + z
        return out

    return fn


def test_resume_after_crash_gives_the_same_csv(tmp_path, weights):
    w = weights[:230]
    ref = run_search(synthetic_metrics, w, chunk_size=50, out_dir=tmp_path / "ref")
    out = tmp_path / "run"
    calls: list[int] = []
    with pytest.raises(Exception, match="simulated crash"):
        run_search(_crash_on_second_chunk(calls), w, chunk_size=50, out_dir=out)
    # atomic: only the finished chunk is there, no results file, no temporaries
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_00000.npz"]
    assert not (out / "bpa_results.csv").exists()
    assert no_temporaries(out)
    calls[:] = [1, 1]  # second run: the callback counts executed chunks, never crashes
    res = run_search(_crash_on_second_chunk(calls), w, chunk_size=50, out_dir=out)
    assert res.stats["chunks_resumed"] == 1 and res.stats["chunks_computed"] == 4
    assert len(calls) == 2 + 4  # chunk 0 was not recomputed
    assert (out / "bpa_results.csv").read_bytes() == ref.path.read_bytes()
    # a finished search resumes to the same file without computing anything
    again = run_search(synthetic_metrics, w, chunk_size=50, out_dir=out)
    assert again.stats["chunks_computed"] == 0 and again.stats["compile_s"] == 0.0
    assert (out / "bpa_results.csv").read_bytes() == ref.path.read_bytes()
    assert no_temporaries(out)


def test_resume_refuses_a_different_search(tmp_path, weights):
    run_search(synthetic_metrics, weights[:20], chunk_size=8, out_dir=tmp_path)
    with pytest.raises(SearchError, match="different search.*weights_sha256"):
        run_search(synthetic_metrics, weights[20:40], chunk_size=8, out_dir=tmp_path)
    with pytest.raises(SearchError, match="different search.*chunk_size"):
        run_search(synthetic_metrics, weights[:20], chunk_size=5, out_dir=tmp_path)
    res = run_search(
        synthetic_metrics, weights[20:40], chunk_size=8, out_dir=tmp_path, resume=False
    )
    assert res.stats["chunks_computed"] == 3
    np.testing.assert_array_equal(read_results_csv(res.path)["lesion_3"], res.treatments[:, 2])
    # a corrupted chunk file is recomputed, with a warning
    (tmp_path / "chunks" / "chunk_00001.npz").write_bytes(b"not a zip")
    with pytest.warns(UserWarning, match="recomputing this chunk"):
        res2 = run_search(synthetic_metrics, weights[20:40], chunk_size=8, out_dir=tmp_path)
    assert res2.stats["chunks_computed"] == 1
    np.testing.assert_array_equal(res2.metrics["mpap"], res.metrics["mpap"])


def test_writes_are_atomic(tmp_path, weights, monkeypatch):
    real_replace = os.replace

    def failing_replace(src, dst):
        if Path(dst).name in ("chunk_00002.npz", "bpa_results.csv"):
            raise OSError("disk full (simulated)")
        return real_replace(src, dst)

    monkeypatch.setattr(combos_mod.os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated"):
        run_search(synthetic_metrics, weights[:40], chunk_size=10, out_dir=tmp_path)
    names = sorted(p.name for p in (tmp_path / "chunks").iterdir())
    assert names == ["chunk_00000.npz", "chunk_00001.npz"]
    assert not (tmp_path / "bpa_results.csv").exists() and no_temporaries(tmp_path)
    monkeypatch.setattr(combos_mod.os, "replace", real_replace)
    res = run_search(synthetic_metrics, weights[:40], chunk_size=10, out_dir=tmp_path)
    assert res.stats["chunks_resumed"] == 2 and res.path.exists() and no_temporaries(tmp_path)


def test_failed_members_are_flagged_not_fatal(tmp_path, weights, direct):
    res = run_search(failing_metrics, weights, chunk_size=128, out_dir=tmp_path)
    c = res.treatments.tolist()
    bad, nonfinite = c.index([5, 7, 11]), c.index([0, 1, 2])
    assert sorted(res.failed.tolist()) == sorted([bad, nonfinite])
    assert res.status[bad] == 3 and res.status[nonfinite] == 0
    assert res.stats["n_failed"] == 2
    for i in (bad, nonfinite):  # every float output of a failed member is NaN
        assert np.isnan(res.metrics["mpap"][i]) and np.isnan(res.metrics["ffr"][i]).all()
        assert res.metrics["converged"][i]  # non-float outputs are kept
    good = res.ok
    for name in ("mpap", "r_mpa", "kl", "ffr"):
        np.testing.assert_allclose(res.metrics[name][good], direct[name][good], rtol=1e-13)
    csv = read_results_csv(res.path)
    assert not csv["ok"][bad] and csv["status"][bad] == 3 and np.isnan(csv["kl"][nonfinite])
    assert csv["ok"].sum() == 1138
    # ranking excludes them
    rk = rank_treatments(csv, BASELINE)
    assert not rk.feasible[bad] and not rk.front[nonfinite] and np.isnan(rk.score[bad])
    assert set(rk.order[-2:].tolist()) == {bad, nonfinite}


def test_search_validation(weights):
    with pytest.raises(SearchError, match="chunk_size"):
        run_search(synthetic_metrics, weights[:4], chunk_size=0, out_dir=None)
    with pytest.raises(SearchError, match=r"\[0, 1\]"):
        run_search(synthetic_metrics, 2 * weights[:4], chunk_size=2, out_dir=None)
    with pytest.raises(SearchError, match="'mpap'.*batch axis first"):
        run_search(lambda w: {"mpap": w.sum()}, weights[:4], chunk_size=2, out_dir=None)
    with pytest.raises(SearchError, match="dict"):
        run_search(lambda w: w.sum(1), weights[:4], chunk_size=2, out_dir=None)


SHARDED_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    import jax
    import cte_jax
    from cte_jax.treatment import combination_weights, lesion_combinations, run_search
    import test_treatment_search as t

    assert jax.device_count() == 2, jax.devices()
    w = combination_weights(lesion_combinations(t.N, t.K), t.N)[:101]
    res = run_search(t.failing_metrics, w, chunk_size=7, out_dir={out!r})
    np.savez({npz!r}, ok=res.ok, status=res.status, traces=np.array(t.TRACE_SHAPES),
             n_devices=res.stats["n_devices"], chunk_size=res.stats["chunk_size"],
             **res.metrics)
    """
)


def test_sharded_equals_unsharded(tmp_path, weights):
    w = weights[:101]
    ref = run_search(failing_metrics, w, chunk_size=7, out_dir=tmp_path / "one")
    assert ref.stats["n_devices"] == 1
    npz = tmp_path / "sharded.npz"
    script = SHARDED_SCRIPT.format(
        tests=str(Path(__file__).parent), out=str(tmp_path / "two"), npz=str(npz)
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(npz)
    assert int(got["n_devices"]) == 2 and int(got["chunk_size"]) == 8  # 7 rounded up
    assert got["traces"].tolist() == [[4, N]]  # each device evaluates its own 4 rows
    np.testing.assert_array_equal(got["ok"], ref.ok)
    np.testing.assert_array_equal(got["status"], ref.status)
    for name, a in ref.metrics.items():
        np.testing.assert_allclose(got[name], a, rtol=1e-13, atol=0, equal_nan=True)
    one = (tmp_path / "one" / "bpa_results.csv").read_text()
    two = (tmp_path / "two" / "bpa_results.csv").read_text()
    assert one.splitlines()[0] == two.splitlines()[0] and len(one.splitlines()) == 102


def test_cli_cpu_devices_split_the_cpu_before_jax_starts(capsys):
    """`cte-jax bpa --cpu-devices N` gives N CPU devices in a fresh process; in a process
    whose backend already runs it keeps the devices and says why; N < 0 is refused."""
    from cte_jax.commands import bpa as bpa_cmd
    from cte_jax.commands._common import CommandError

    script = ("import jax\nfrom cte_jax.commands.bpa import _use_cpu_devices\n"
              "_use_cpu_devices(3)\nprint(len(jax.devices('cpu')))")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-1] == "3"
    have = len(jax.devices("cpu"))  # this process's backend is running
    bpa_cmd._use_cpu_devices(have + 2)
    assert len(jax.devices("cpu")) == have
    assert "needs a fresh process" in capsys.readouterr().err
    with pytest.raises(CommandError, match="--cpu-devices"):
        bpa_cmd._use_cpu_devices(-1)


# --------------------------------------------------------------------- ranking


def brute_force_front(f: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    """O(n²) textbook definition: feasible and dominated by no feasible point."""
    n = len(f)
    out = np.zeros(n, dtype=bool)
    for i in range(n):
        if not feasible[i]:
            continue
        dominated = False
        for j in range(n):
            if j != i and feasible[j]:
                if all(f[j] <= f[i]) and any(f[j] < f[i]):
                    dominated = True
                    break
        out[i] = not dominated
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pareto_front_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    f = rng.integers(0, 6, size=(300, 3)).astype(float)  # many ties and duplicates
    f[rng.integers(0, 300, 10), rng.integers(0, 3, 10)] = np.nan
    feasible = rng.random(300) > 0.1
    front = pareto_front(f, feasible)
    want = brute_force_front(f, feasible & np.isfinite(f).all(1))
    np.testing.assert_array_equal(front, want)
    assert 0 < front.sum() < 300
    # continuous values too
    g = rng.normal(size=(200, 3))
    np.testing.assert_array_equal(pareto_front(g), brute_force_front(g, np.ones(200, bool)))
    # non-dominated sorting: layer r is the front of what remains after layers < r
    ranks = pareto_ranks(f, feasible)
    ok = feasible & np.isfinite(f).all(1)
    assert (ranks[~ok] == -1).all() and (ranks[ok] >= 0).all()
    remaining = ok.copy()
    for r in range(ranks.max() + 1):
        np.testing.assert_array_equal(ranks == r, brute_force_front(f, remaining))
        remaining &= ranks != r


def test_pareto_ties_and_small_cases():
    f = np.array([[1.0, 2.0], [1.0, 2.0], [2.0, 1.0], [2.0, 2.0], [0.5, 3.0]])
    np.testing.assert_array_equal(pareto_front(f), [True, True, True, False, True])
    assert not pareto_front(f, np.zeros(5, bool)).any()


def test_weighted_score_definition():
    d = np.array([[-3.0, -0.01, -0.1], [-1.0, -0.03, -0.05], [0.0, 0.0, 0.0], [np.nan, 0, 0]])
    s = weighted_score(d)
    # min-max over rows 0-2: col0 (0, 2/3, 1), col1 (2/3, 0, 1), col2 (0, 0.5, 1)
    np.testing.assert_allclose(s[:3], [(0 + 2 / 3 + 0) / 3, (2 / 3 + 0 + 0.5) / 3, 1.0])
    assert np.isnan(s[3])
    np.testing.assert_allclose(weighted_score(d, [1, 0, 0])[:3], [0, 2 / 3, 1])
    # zero spread contributes nothing
    np.testing.assert_allclose(weighted_score(np.array([[1.0, 5.0], [2.0, 5.0]])), [0, 0.5])
    with pytest.raises(ValueError, match="not all zero"):
        weighted_score(d, [0, 0, 0])
    with pytest.raises(ValueError, match="2 criterion weights for 3"):
        weighted_score(d, [1, 1])


def test_rank_treatments_on_search_results(tmp_path, weights):
    res = run_search(synthetic_metrics, weights, chunk_size=300, out_dir=None)
    rk = rank_treatments(res.metrics, BASELINE, ok=res.ok)
    assert rk.criteria == ("mpap", "r_mpa", "kl")
    np.testing.assert_allclose(rk.deltas[:, 0], res.metrics["mpap"] - 22.0)
    # best per criterion is the argmin of that Δ; the mpap optimum is known
    for j, c in enumerate(rk.criteria):
        assert rk.best[c] == int(np.argmin(rk.deltas[:, j]))
    assert set(res.treatments[rk.best["mpap"]]) == set(np.argsort(EFFECT)[-3:])
    # the score's minimiser is on the front, the order is by score
    assert rk.front[rk.best["score"]] and rk.order[0] == rk.best["score"]
    assert np.all(np.diff(rk.score[rk.order]) >= 0)
    assert rk.front.sum() == (rk.pareto_rank == 0).sum() > 0
    np.testing.assert_array_equal(rk.front, brute_force_front(rk.deltas, rk.feasible))
    path = tr.write_ranking_csv(tmp_path / "ranking.csv", rk, res.treatments)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("rank,treatment,lesion_1,lesion_2,lesion_3,feasible,on_front")
    assert lines[1].split(",")[1] == str(rk.best["score"]) and len(lines) == 1141
    with pytest.raises(KeyError, match="'kl' missing from the baseline"):
        rank_treatments(res.metrics, {"mpap": 22.0, "r_mpa": 0.49})


def test_treatment_api_is_documented():
    docs = "\n".join(p.read_text() for p in
                     (Path(__file__).resolve().parents[1] / "docs").glob("*.md"))
    directives = set(re.findall(r"^::: ([\w.]+)", docs, flags=re.M))
    modules = (tr.bpa, tr.combos, tr.search, tr.ranking, tr.uncertain)
    assert {m.__name__ for m in modules} <= directives
    for name in tr.__all__:
        homes = [m.__name__ for m in modules if name in m.__all__ or getattr(tr, name) is m]
        assert homes, f"{name} is exported by cte_jax.treatment but by no documented module"


def test_bpa_command_default_chunk_is_one_treatment_per_cpu_device():
    from types import SimpleNamespace

    from cte_jax.commands.bpa import default_chunk

    cpu = [SimpleNamespace(platform="cpu")] * 2
    gpu = [SimpleNamespace(platform="gpu")] * 4
    assert default_chunk(cpu) == 2
    assert default_chunk(cpu[:1]) == 1
    assert default_chunk(gpu) == 32
