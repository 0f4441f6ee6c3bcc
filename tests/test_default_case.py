"""The built-in default case: generated network, lungs, parametric and file inflows."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cte_jax import Network, wall
from cte_jax import default_case as dc
from cte_jax.inflow import (
    DEFAULT_CARDIAC_OUTPUT,
    Inflow,
    InflowError,
    parametric_inflow,
    read_inflow,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QIN = SHARED / "data" / "colebank2021" / "inputs" / "QIN.dat"


@pytest.fixture(scope="module")
def net() -> Network:
    return dc.default_network()


@pytest.fixture(scope="module")
def arrays(net):
    return {
        "r": np.asarray(net.radius),
        "L": np.asarray(net.length),
        "prox": np.asarray(net.proximal),
        "dist": np.asarray(net.distal),
    }


@pytest.fixture(scope="module")
def lungs():
    return dc.default_lungs()


def _digest(net: Network) -> str:
    h = hashlib.sha256()
    for a in (net.length, net.radius, net.proximal, net.distal):
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    h.update(repr(net.topology.daughters).encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------- network


def test_counts(net):
    s = net.summary()
    assert 150 <= s["n_vessels"] <= 300
    assert 90 <= s["n_terminals"] <= 115
    assert 1 <= s["n_trifurcations"] <= 3
    assert s["n_bifurcations"] > 10 * s["n_trifurcations"]
    assert s["n_joints"] == 0


def test_breadth_first_numbering(net):
    t = net.topology
    assert t.order == tuple(range(net.n_vessels))
    assert t.root == 0
    assert t.daughters[0] == (1, 2)
    assert t.daughters[1] == (3, 4)  # left upper, left lower lobe
    assert t.daughters[2] == (5, 6, 7)  # right upper, middle, lower lobe: a trifurcation


def test_rebuild_validates(net, arrays):
    """The arrays describe a valid network (Network.build re-validates them)."""
    again = Network.build(
        arrays["L"],
        arrays["r"],
        net.topology.daughters,
        terminals=net.terminals,
        proximal=arrays["prox"],
        distal=arrays["dist"],
        centerlines=[np.asarray(c) for c in net.centerlines],
    )
    assert again.topology == net.topology


def test_physiological_sizes(net, arrays):
    r, L = arrays["r"], arrays["L"]
    term = np.asarray(net.terminals)
    assert 1.2 <= r[0] <= 1.4 and 4.0 <= L[0] <= 5.0  # MPA
    assert 0.8 <= r[1] <= 1.1 and 0.8 <= r[2] <= 1.1  # LPA, RPA
    assert r[2] > r[1]  # the right lung is larger
    assert np.all((r[term] >= 0.05) & (r[term] <= 0.2))
    assert 0.08 <= r[term].mean() <= 0.14
    assert L.min() >= 0.2 and L.max() <= 6.0
    assert 60.0 < float(net.volume()) < 200.0  # ml


def test_radii_decrease_down_every_path(net, arrays):
    r = arrays["r"]
    for v, p in enumerate(net.topology.parent):
        if p >= 0:
            assert r[v] < r[p], v


def test_generalised_murray_law(net, arrays):
    """r_p^γ = Σ r_d^γ at every junction, to rounding (radii follow from flow fractions)."""
    r, g = arrays["r"], dc.BRANCHING_EXPONENT
    for p, ds in net.topology.junctions:
        lhs, rhs = r[p] ** g, np.sum(r[list(ds)] ** g)
        assert abs(lhs - rhs) <= 1e-12 * lhs, (p, ds)


def test_asymmetric_bifurcations(net, arrays):
    r = arrays["r"]
    kappa = []
    for p, ds in net.topology.junctions_of_degree(2):
        if p in (0,):
            continue  # LPA/RPA split follows the lung volumes
        a, b = sorted(r[list(ds)])
        kappa.append((a / b) ** 2)
    kappa = np.asarray(kappa)
    assert kappa.min() >= 0.25 and kappa.max() <= 1.0 + 1e-12
    assert 0.5 <= kappa.mean() <= 0.75


def test_deterministic(net):
    assert dc.default_network() is net  # cached
    before = _digest(net)
    dc._generate.cache_clear()
    try:
        t0 = time.perf_counter()
        fresh = dc.default_network()
        elapsed = time.perf_counter() - t0
    finally:
        dc._generate.cache_clear()
    assert fresh is not net
    assert _digest(fresh) == before
    assert elapsed < 5.0  # typically ≈ 0.5 s


def test_same_in_a_fresh_process(net):
    code = (
        "import hashlib, numpy as np\n"
        "from cte_jax.default_case import default_network\n"
        "n = default_network(); h = hashlib.sha256()\n"
        "for a in (n.length, n.radius, n.proximal, n.distal):\n"
        "    h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())\n"
        "h.update(repr(n.topology.daughters).encode()); print(h.hexdigest())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == _digest(net)


def test_geometry_is_connected(net, arrays):
    prox, dist = arrays["prox"], arrays["dist"]
    for v, p in enumerate(net.topology.parent):
        if p >= 0:
            np.testing.assert_array_equal(prox[v], dist[p])
    for v, c in enumerate(net.centerlines):
        c = np.asarray(c)
        np.testing.assert_array_equal(c[0], prox[v])
        np.testing.assert_array_equal(c[-1], dist[v])
        arc = np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))
        np.testing.assert_allclose(arrays["L"][v], arc, rtol=1e-12)
        chord = np.linalg.norm(dist[v] - prox[v])
        assert chord <= arc <= 1.05 * chord  # gently curved


def test_end_points_inside_their_lung(net, arrays, lungs):
    left, right = lungs
    t = net.topology
    dist = arrays["dist"]
    in_left, in_right = left.contains(dist), right.contains(dist)
    sub_left, sub_right = set(t.downstream(1)), set(t.downstream(2))
    assert len(sub_left) + len(sub_right) == net.n_vessels - 3
    # The hila (LPA and RPA distal ends) are inside too; the MPA ends in the mediastinum.
    for v in sub_left | {1}:
        assert in_left[v] and not in_right[v], v
    for v in sub_right | {2}:
        assert in_right[v] and not in_left[v], v
    assert not in_left[0] and not in_right[0]
    for v in net.terminals:
        assert in_left[v] or in_right[v]
    # Terminals of each lung are spread over it, not clumped.
    for side, sub in ((left, sub_left), (right, sub_right)):
        ends = dist[[v for v in net.terminals if v in sub]]
        ext = side.bounds[1] - side.bounds[0]
        assert np.all(np.ptp(ends, axis=0) > 0.5 * ext)


def test_lung_meshes(lungs):
    left, right = lungs
    for m in (left, right):
        assert m.is_watertight and m.is_winding_consistent
        assert m.volume > 0
    assert 800 < left.volume < right.volume < 2500  # ml; left smaller (cardiac notch)
    assert left.bounds[0, 0] > 0 > right.bounds[1, 0]  # left at +x, right at −x
    # Fresh copies: modifying one does not change the next.
    left.vertices[:] = 0.0
    again, _ = dc.default_lungs()
    assert again.volume > 800


def test_lung_points():
    pts = dc.default_lung_points(3000)
    assert pts.shape == (3000, 3)
    np.testing.assert_array_equal(pts, dc.default_lung_points(3000))
    left, right = dc.default_lungs()
    n_left = int(np.sum(pts[:, 0] > 0))
    assert np.all(pts[:n_left, 0] > 0) and np.all(pts[n_left:, 0] < 0)  # left first
    assert 0.35 < n_left / 3000 < 0.55
    sub = pts[::10]
    assert np.all(left.contains(sub) | right.contains(sub))
    assert dc.default_lung_points().shape == (20000, 3)
    for bad in (10, 2.5, True, "100"):
        with pytest.raises(ValueError, match="n must be"):
            dc.default_lung_points(bad)


def test_default_case_bundle():
    case = dc.default_case()
    assert case.network is dc.default_network()
    assert isinstance(case.inflow, Inflow)
    assert float(case.inflow.mean()) == pytest.approx(DEFAULT_CARDIAC_OUTPUT, rel=1e-12)
    assert len(case.lungs) == 2
    assert case.k_large == (2.5e6, -15.0, 6.4e4)
    assert case.k_small == (2.5e7, -15.0, 8.0e5)
    assert (case.z_terminal, case.alpha, case.beta, case.r_min) == (1e5, 0.88, 0.68, 0.00075)
    # The stiffness constants plug into the wall law.
    ehr = wall.StiffnessLaw(*case.k_large)(case.network.radius)
    assert np.all(np.asarray(ehr) > 0)
    with pytest.raises(AttributeError):
        case.alpha = 1.0  # frozen


# ----------------------------------------------------------------------------- inflow


@pytest.mark.parametrize("co", [DEFAULT_CARDIAC_OUTPUT, 50.0, 140.1])
@pytest.mark.parametrize("ef", [0.25, 0.35, 0.5])
def test_parametric_inflow_mean_and_shape(co, ef):
    f = parametric_inflow(cardiac_output=co, ejection_fraction=ef, n_samples=4096)
    q = np.asarray(f.samples)
    assert f.period == 0.85 and f.n_samples == 4096
    assert float(f.mean()) == pytest.approx(co, rel=1e-13)
    k_peak, k_min = int(np.argmax(q)), int(np.argmin(q))
    assert 0.3 * ef * 4096 < k_peak < 0.55 * ef * 4096  # early, rounded peak
    assert q[k_min] < 0 and abs(q[k_min]) <= 0.06 * q[k_peak]  # small backflow …
    assert ef * 4096 < k_min < (ef + 0.1) * 4096  # … right after ejection
    assert np.all(q[int((ef + 0.1) * 4096) + 1 :] == 0.0)  # diastole
    assert q[0] == 0.0


def test_parametric_inflow_default():
    f = parametric_inflow()
    assert 83.0 <= DEFAULT_CARDIAC_OUTPUT <= 100.0
    assert float(f.mean()) == pytest.approx(DEFAULT_CARDIAC_OUTPUT, rel=1e-13)
    assert f.n_samples == 16384
    q = np.asarray(f.samples)
    assert 350 < q.max() < 600 and -40 < q.min() < 0


def test_parametric_inflow_periodic_and_smooth():
    f = parametric_inflow(n_samples=4096)
    t = np.linspace(0.0, 0.85, 777)
    np.testing.assert_allclose(np.asarray(f(t + 0.85)), np.asarray(f(t)), atol=1e-9)
    np.testing.assert_allclose(np.asarray(f(t - 2 * 0.85)), np.asarray(f(t)), atol=1e-9)

    def slope_jump(k):
        q = np.asarray(parametric_inflow(n_samples=k).samples)
        dq = np.diff(np.r_[q, q[0]])
        return np.max(np.abs(np.diff(np.r_[dq, dq[0]]))) / np.max(np.abs(dq))

    # C¹: relative jumps of the discrete slope vanish under refinement (a kink would keep
    # them constant). They fall like h^½, set by the s^{3/2} upstroke at t = 0.
    j1, j2 = slope_jump(1024), slope_jump(16384)
    assert j2 < 0.05 and j2 < 0.3 * j1


def test_parametric_inflow_no_backflow():
    q = np.asarray(parametric_inflow(backflow=0.0, n_samples=1024).samples)
    assert q.min() == 0.0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"period": 0.0}, "period"),
        ({"period": -1.0}, "period"),
        ({"period": float("nan")}, "period"),
        ({"period": "0.85"}, "period"),
        ({"cardiac_output": 0.0}, "cardiac_output"),
        ({"cardiac_output": float("inf")}, "cardiac_output"),
        ({"ejection_fraction": 0.0}, "ejection_fraction"),
        ({"ejection_fraction": 0.95}, "ejection_fraction"),
        ({"ejection_fraction": None}, "ejection_fraction"),
        ({"backflow": -0.1}, "backflow"),
        ({"backflow": 0.5}, "backflow"),
        ({"n_samples": 8}, "n_samples"),
        ({"n_samples": 100.0}, "n_samples"),
        ({"n_samples": True}, "n_samples"),
        ({"n_samples": 20, "ejection_fraction": 0.1}, "n_samples"),
    ],
)
def test_parametric_inflow_validation(kwargs, name):
    with pytest.raises(ValueError, match=name):
        parametric_inflow(**kwargs)


# ----------------------------------------------------------------------------- read_inflow


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _two_columns(k: int = 20, period: float = 0.8, closed: bool = True) -> tuple[str, np.ndarray]:
    n = k + 1 if closed else k
    t = np.arange(n) * period / k
    q = 100.0 + 50.0 * np.sin(2 * np.pi * t / period)
    rows = "".join(f"{float(a)!r} {float(b)!r}\n" for a, b in zip(t, q, strict=True))
    return rows, q[:k]


def test_read_reference_qin():
    if not QIN.exists():
        pytest.skip(f"third-party data not available: {QIN}")
    f = read_inflow(QIN, period=0.85)
    raw = np.loadtxt(QIN)
    assert raw.size == 16385
    assert f.n_samples == 16384 and f.period == 0.85
    np.testing.assert_array_equal(np.asarray(f.samples), raw[:-1])
    assert float(f.mean()) == pytest.approx(140.1, abs=0.05)
    with pytest.raises(InflowError, match="period="):
        read_inflow(QIN)


def test_read_two_columns(tmp_path):
    text, q = _two_columns(k=20, period=0.8)
    f = read_inflow(_write(tmp_path / "a.dat", text))
    assert f.period == pytest.approx(0.8) and f.n_samples == 20
    np.testing.assert_allclose(np.asarray(f.samples), q)
    # Same data with the period given; and with the end point left out of the file.
    g = read_inflow(tmp_path / "a.dat", period=0.8)
    np.testing.assert_allclose(np.asarray(g.samples), q)
    text_open, _ = _two_columns(k=20, period=0.8, closed=False)
    h = read_inflow(_write(tmp_path / "b.dat", text_open), period=0.8)
    assert h.n_samples == 20 and h.period == pytest.approx(0.8)
    np.testing.assert_allclose(np.asarray(h.samples), q)
    # Commas, comments and blank lines.
    csv = "# t, q\n\n" + text.replace(" ", ", ").replace("\n", "  # row\n", 3)
    np.testing.assert_allclose(np.asarray(read_inflow(_write(tmp_path / "c.csv", csv)).samples), q)


def test_read_one_column(tmp_path):
    q = np.r_[np.linspace(0, 10, 11), np.linspace(9, 1, 9)]
    p = _write(tmp_path / "q.txt", "\n".join(repr(float(x)) for x in q))
    f = read_inflow(p, period=1.0)  # endpoint=True: last value is t = T, dropped
    np.testing.assert_array_equal(np.asarray(f.samples), q[:-1])
    g = read_inflow(p, period=1.0, endpoint=False)
    np.testing.assert_array_equal(np.asarray(g.samples), q)
    with pytest.raises(InflowError, match="period"):
        read_inflow(p)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "no data rows"),
        ("# only a comment\n\n", "no data rows"),
        ("0 1\n0.1 x\n0.2 3\n", r":2: non-numeric value 'x'"),
        ("0 1\n0.1 2\n0.2\n0.3 4\n0.4 5\n0.5 1\n", r":3: 1 column\(s\) where line 1 has 2"),
        ("0 1 2\n0.1 2 3\n", r":1: 3 columns"),
        ("0, 1\n0.1,, 2\n", r":2: empty field"),
        (",\n", r":1: empty field"),
        ("0 1\n0.1 nan\n0.2 3\n", r":2: non-finite value 'nan'"),
        ("0 1\n0.1 2\n0.1 3\n0.3 4\n0.4 5\n0.5 1\n", r"line 3: times must increase"),
        ("0 1\n0.2 2\n0.1 3\n0.3 4\n0.4 5\n0.5 1\n", r"line 3: times must increase"),
        ("0.1 1\n0.2 2\n0.3 3\n0.4 4\n0.5 5\n0.6 1\n", "start at 0"),
        ("0 1\n0.1 2\n0.2 1\n", "at least 5"),
    ],
)
def test_read_bad_files(tmp_path, content, match):
    p = _write(tmp_path / "bad.dat", content)
    with pytest.raises(InflowError, match=match) as err:
        read_inflow(p)
    assert "bad.dat" in str(err.value)


def test_read_bad_paths_and_periods(tmp_path):
    with pytest.raises(InflowError, match="not found"):
        read_inflow(tmp_path / "missing.dat")
    with pytest.raises(InflowError, match="cannot read"):
        read_inflow(tmp_path)  # a directory
    (tmp_path / "bin.dat").write_bytes(b"\xff\xfe\x00\x81 binary")
    with pytest.raises(InflowError, match="not a text file"):
        read_inflow(tmp_path / "bin.dat")
    text, _ = _two_columns(k=20, period=0.8)
    p = _write(tmp_path / "a.dat", text)
    with pytest.raises(InflowError, match="beyond the period"):
        read_inflow(p, period=0.5)
    for bad in (0.0, -1.0, float("nan"), "0.8"):
        with pytest.raises(InflowError, match="period"):
            read_inflow(p, period=bad)


_CORRUPTIONS = ("word", "nan", "drop_field", "extra_field", "repeat_time")


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(kind=st.sampled_from(_CORRUPTIONS), row=st.integers(1, 19), k=st.integers(6, 40))
def test_read_corrupted_file_names_the_line(tmp_path, kind, row, k):
    text, _ = _two_columns(k=k, period=0.8)
    lines = text.splitlines()
    row = min(row, len(lines) - 1)
    t, q = lines[row].split()
    lines[row] = {
        "word": f"{t} abc",
        "nan": f"{t} nan",
        "drop_field": t,
        "extra_field": f"{t} {q} 1.0",
        "repeat_time": f"{lines[row - 1].split()[0]} {q}",
    }[kind]
    p = _write(tmp_path / f"c_{kind}_{row}_{k}.dat", "\n".join(lines) + "\n")
    with pytest.raises(InflowError, match=rf"(:{row + 1}:|line {row + 1}:)"):
        read_inflow(p)


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(content=st.text(alphabet=st.sampled_from(list("0123456789.-+e ,;#\n\tnaix")), max_size=200))
def test_read_arbitrary_text_never_crashes(tmp_path, content):
    p = tmp_path / "any.dat"
    p.write_text(content)
    for period in (None, 0.85):
        try:
            f = read_inflow(p, period=period)
        except InflowError:
            continue
        assert isinstance(f, Inflow) and np.all(np.isfinite(np.asarray(f.samples)))


# ----------------------------------------------------------------------------- docs


def test_docs_usage_snippet_runs():
    md = (Path(__file__).resolve().parents[1] / "docs" / "default_case.md").read_text()
    blocks = [b.split("```", 1)[0] for b in md.split("```python\n")[1:]]
    assert blocks
    for code in blocks:
        exec(compile(code, "docs/default_case.md", "exec"), {})
