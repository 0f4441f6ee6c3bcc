"""Readers and writers: valid files load; malformed ones are rejected with a clear error."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cte_jax import Network, NetworkError
from cte_jax.io import (
    ReaderError,
    attach_centerlines,
    read_centerlines,
    read_lung_points,
    read_openbf,
    read_reference_inputs,
    read_reference_network,
    write_reference_inputs,
)

HYP = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def sample_network() -> Network:
    return Network.build(
        [4.02, 2.5, 3.1, 1.25, 0.8, 0.66, 1.9],
        [1.28, 0.9, 0.95, 0.41, 0.33, 0.3, 0.5],
        [[1, 2], [3, 4, 5], [6], [], [], [], []],
        terminals=[3, 4, 5, 6],
    )


def write_sample(d: Path) -> Path:
    return write_reference_inputs(sample_network(), d)


# --- reference text format -------------------------------------------------------------


def test_reference_normotensive_loads(colebank_dir):
    inp = read_reference_inputs(colebank_dir / "inputs" / "normotensive")
    s = inp.network.summary()
    assert (s["n_vessels"], s["n_terminals"], s["n_bifurcations"], s["n_trifurcations"]) == (
        226,
        114,
        111,
        1,
    )
    assert inp.network.topology.daughters[71] == (81, 203, 82)  # the one trifurcation
    assert inp.parameters["Z0"] == 1e5 and inp.parameters["tot_ves"] == 226
    assert inp.ring_lesions == () and inp.web_lesions == ()
    # mean length/radius as reported in the paper's results section (1.82 ± 1.28, 0.23 ± 0.22)
    L, r = np.asarray(inp.network.length), np.asarray(inp.network.radius)
    assert abs(L.mean() - 1.82) < 0.01 and abs(r.mean() - 0.23) < 0.01


@pytest.mark.parametrize("case", ["case_a", "case_b", "case_c", "case_d"])
def test_reference_cases_load_with_lesions(colebank_dir, case):
    inp = read_reference_inputs(colebank_dir / "inputs" / case)
    assert inp.network.n_vessels == 237
    assert len(inp.ring_lesions) == 9 and len(inp.web_lesions) == 11
    assert len(inp.network.topology.junctions_of_degree(1)) == 11  # web joints
    assert {r.vessel for r in inp.ring_lesions} == set(inp.ring_junctions)
    assert inp.parameters["tot_stiff"] == len(inp.stiff)


def test_reference_round_trip(tmp_path, colebank_dir):
    for net in (sample_network(), read_reference_network(colebank_dir / "inputs" / "normotensive")):
        d = write_reference_inputs(net, tmp_path / f"rt{net.n_vessels}")
        back = read_reference_network(d)
        np.testing.assert_array_equal(back.length, net.length)
        np.testing.assert_array_equal(back.radius, net.radius)
        assert back.topology == net.topology


def test_round_trip_with_ring_marker(tmp_path):
    net = sample_network()
    d = write_reference_inputs(net, tmp_path / "x", ring_junctions=(0,))
    (d / "Sten.txt").write_text("0 0.9 0.5\n")
    inp = read_reference_inputs(d)
    assert inp.ring_junctions == (0,) and inp.ring_lesions[0].severity == 0.9
    with pytest.raises(NetworkError, match="not a bifurcation"):
        write_reference_inputs(net, tmp_path / "y", ring_junctions=(1,))


def _edit(path: Path, fn) -> None:
    path.write_text(fn(path.read_text()))


CORRUPTIONS = {
    "negative radius": (
        "Dimensions.txt",
        lambda s: s.replace("\t0.9\t0.9", "\t-0.9\t-0.9", 1),
        "non-positive radius",
    ),
    "zero length": ("Dimensions.txt", lambda s: "0.0" + s[s.index("\t") :], "non-positive length"),
    "tapered": ("Dimensions.txt", lambda s: s.replace("\t0.9\t0.9", "\t0.9\t0.7", 1), "tapered"),
    "text": ("Dimensions.txt", lambda s: s.replace("2.5", "two", 1), "not a number"),
    "nan": ("Dimensions.txt", lambda s: s.replace("2.5", "nan", 1), "not finite"),
    "missing column": ("Dimensions.txt", lambda s: s.replace("\t0.9\t0.9", "\t0.9", 1), "columns"),
    "two parents": ("connectivity.txt", lambda s: s + "2\t3\t0\t0\n", "already has a junction"),
    "shared daughter": ("connectivity.txt", lambda s: s.replace("2\t6", "2\t3"), "two parents"),
    "daughter out of range": ("connectivity.txt", lambda s: s.replace("2\t6", "2\t9"), "outside"),
    "four daughters": (
        "connectivity.txt",
        lambda s: s.replace("1\t3\t4\t5", "1\t3\t4\t5\t6"),
        "columns",
    ),
    "no daughters": (
        "connectivity.txt",
        lambda s: s.replace("2\t6\t0\t0", "2\t0\t0\t0"),
        "no daughters",
    ),
    "terminal dropped": ("terminal_vessels.txt", lambda s: s.replace("6", ""), "missing from"),
    "terminal extra": ("terminal_vessels.txt", lambda s: s.strip() + "\t1\n", "has daughters"),
    "terminals empty": ("terminal_vessels.txt", lambda s: "", "no terminal"),
    "dimensions empty": ("Dimensions.txt", lambda s: "", "empty"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_reference_corruptions_rejected(tmp_path, name):
    fname, fn, match = CORRUPTIONS[name]
    d = write_sample(tmp_path / "case")
    _edit(d / fname, fn)
    with pytest.raises(ValueError, match=match):
        read_reference_inputs(d)


def test_reference_missing_files(tmp_path):
    with pytest.raises(ReaderError, match="not a directory"):
        read_reference_inputs(tmp_path / "nope")
    d = write_sample(tmp_path / "case")
    (d / "terminal_vessels.txt").unlink()
    with pytest.raises(ReaderError, match="file not found"):
        read_reference_inputs(d)


def test_lesion_files_validated(tmp_path):
    d = write_sample(tmp_path / "case")
    (d / "Sten.txt").write_text("0 0.9 0.5\n")
    with pytest.raises(ReaderError, match="ring marker"):
        read_reference_inputs(d)
    (d / "Sten.txt").write_text("42 0.9 0.5\n")
    with pytest.raises(ReaderError, match="not in the network"):
        read_reference_inputs(d)
    d2 = write_reference_inputs(sample_network(), tmp_path / "c2", ring_junctions=(0,))
    (d2 / "Sten.txt").write_text("0 1.2 0.5\n")
    with pytest.raises(ReaderError, match=r"outside \[0, 1\)"):
        read_reference_inputs(d2)
    (d2 / "Sten.txt").write_text("")
    (d2 / "Screen.txt").write_text("1 0.009 0.5\n")
    with pytest.raises(ReaderError, match="1-to-1 joint"):
        read_reference_inputs(d2)
    (d2 / "Screen.txt").write_text("2 -0.009 0.5\n")
    with pytest.raises(ReaderError, match="must be positive"):
        read_reference_inputs(d2)
    (d2 / "Screen.txt").write_text("2 0.009 0.5\n")  # 2 -> (3,)? no: 2 -> (6,), not 3
    with pytest.raises(ReaderError, match="1-to-1 joint"):
        read_reference_inputs(d2)


def test_pars_counts_checked(tmp_path, colebank_dir):
    d = tmp_path / "n"
    shutil.copytree(colebank_dir / "inputs" / "normotensive", d)
    _edit(d / "pars.txt", lambda s: s.replace(" 226 114 ", " 225 114 "))
    with pytest.raises(ReaderError, match="tot_ves"):
        read_reference_inputs(d)


@HYP
@given(data=st.data())
def test_reference_random_corruption_never_crashes(tmp_path_factory, data):
    """Random edits of valid files: either a valid network or a ValueError, never a crash."""
    d = write_sample(tmp_path_factory.mktemp("fuzz"))
    fname = data.draw(
        st.sampled_from(["Dimensions.txt", "connectivity.txt", "terminal_vessels.txt"])
    )
    text = (d / fname).read_text()
    tokens = text.replace("\n", " \n ").split(" ")
    op = data.draw(st.sampled_from(["replace", "delete", "insert", "truncate", "bytes"]))
    if op == "truncate":
        text = text[: data.draw(st.integers(0, len(text)))]
    elif op == "bytes":
        pos = data.draw(st.integers(0, len(text)))
        text = text[:pos] + data.draw(st.text(max_size=5)) + text[pos:]
    else:
        i = data.draw(st.integers(0, len(tokens) - 1))
        tok = data.draw(st.sampled_from(["-1", "0", "7", "99", "x", "1e400", "0.5", "", "\t"]))
        if op == "replace":
            tokens[i] = tok
        elif op == "delete":
            del tokens[i]
        else:
            tokens.insert(i, tok)
        text = " ".join(tokens).replace(" \n ", "\n")
    (d / fname).write_text(text)
    try:
        inp = read_reference_inputs(d)
    except ValueError as exc:
        assert str(exc)  # a message, not a bare exception
        return
    # accepted: it must genuinely be a valid network (re-validate from scratch)
    net = inp.network
    assert np.all(np.asarray(net.length) > 0) and np.all(np.asarray(net.radius) > 0)
    Network.build(net.length, net.radius, net.topology.daughters, terminals=net.terminals)


# --- openBF YAML ------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["cca", "uta", "ibif"])
def test_openbf_cases_load_in_cgs(boileau_dir, case):
    c = read_openbf(boileau_dir / case / f"{case}.yaml")
    raw = yaml.safe_load((boileau_dir / case / f"{case}.yaml").read_text())
    # PyYAML reads exponents without a sign (700.0e3) as strings; the reader does not
    v0 = {k: float(v) for k, v in raw["network"][0].items() if k in ("L", "R0", "E", "h0")}
    assert c.network.length[0] == pytest.approx(v0["L"] * 100)
    assert c.network.radius[0] == pytest.approx(v0["R0"] * 100)
    # Eh/r0 is invariant to the length unit but scales ×10 from Pa to dyn/cm²
    assert c.ehr[0] == pytest.approx(v0["E"] * v0["h0"] / v0["R0"] * 10)
    assert c.rho == pytest.approx(1.06) and c.mu == pytest.approx(0.04)
    assert set(c.windkessel) == set(c.network.terminals)
    r1, r2, cc = c.windkessel[c.network.terminals[0]]
    vt = {k: float(raw["network"][c.network.terminals[0]][k]) for k in ("R1", "R2", "Cc")}
    assert (r1, r2, cc) == pytest.approx((vt["R1"] * 1e-5, vt["R2"] * 1e-5, vt["Cc"] * 1e5))
    inlet = np.loadtxt(boileau_dir / case / raw["inlet_file"])
    assert c.inflow.period == pytest.approx(inlet[-1, 0])
    assert float(c.inflow.mean()) == pytest.approx(inlet[:-1, 1].mean() * 1e6, rel=1e-12)


def test_openbf_bifurcation_topology(boileau_dir):
    c = read_openbf(boileau_dir / "ibif" / "ibif.yaml")
    assert c.network.topology.daughters[0] == (1, 2)
    assert c.network.topology.labels == ("parent", "d1", "d2")


def _openbf_doc():
    return {
        "project_name": "t",
        "inlet_file": "in.dat",
        "blood": {"rho": 1060.0, "mu": 4e-3},
        "network": [
            {"label": "p", "sn": 1, "tn": 2, "L": 0.1, "E": 4e5, "R0": 0.01, "h0": 1e-3},
            {
                "label": "a",
                "sn": 2,
                "tn": 3,
                "L": 0.1,
                "E": 4e5,
                "R0": 0.007,
                "h0": 1e-3,
                "R1": 1e8,
                "R2": 1e9,
                "Cc": 1e-10,
            },
            {
                "label": "b",
                "sn": 2,
                "tn": 4,
                "L": 0.1,
                "E": 4e5,
                "R0": 0.007,
                "h0": 1e-3,
                "R1": 1e8,
                "R2": 1e9,
                "Cc": 1e-10,
            },
        ],
    }


def _write_openbf(d: Path, doc) -> Path:
    t = np.linspace(0, 1, 11)
    np.savetxt(d / "in.dat", np.c_[t, 1e-6 * (1 + np.sin(2 * np.pi * t))])
    p = d / "case.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_openbf_synthetic_valid(tmp_path):
    c = read_openbf(_write_openbf(tmp_path, _openbf_doc()))
    assert c.network.n_vessels == 3 and c.network.terminals == (1, 2)


OPENBF_BAD = {
    "missing L": (lambda d: d["network"][0].pop("L"), "missing required key 'L'"),
    "negative R0": (lambda d: d["network"][1].update(R0=-0.01), "must be positive"),
    "string E": (lambda d: d["network"][0].update(E="stiff"), "not a number"),
    "no windkessel": (
        lambda d: [d["network"][2].pop(k) for k in ("R1", "R2", "Cc")],
        "no Windkessel",
    ),
    "partial windkessel": (lambda d: d["network"][2].pop("Cc"), "missing required key 'Cc'"),
    "converging": (lambda d: d["network"][2].update(tn=3), "both end at node"),
    "tapered": (
        lambda d: (d["network"][0].pop("R0"), d["network"][0].update(Rp=0.01, Rd=0.008)),
        "tapered",
    ),
    "no network": (lambda d: d.pop("network"), "non-empty list"),
    "bad node": (lambda d: d["network"][0].update(sn="one"), "integer node id"),
    "wk inside": (lambda d: d["network"][0].update(R1=1.0, R2=1.0, Cc=1.0), "not an outlet"),
    "two inlets": (lambda d: d["network"][2].update(sn=7), "not reachable"),
}


@pytest.mark.parametrize("name", sorted(OPENBF_BAD))
def test_openbf_malformed_rejected(tmp_path, name):
    fn, match = OPENBF_BAD[name]
    doc = _openbf_doc()
    fn(doc)
    with pytest.raises(ValueError, match=match):
        read_openbf(_write_openbf(tmp_path, doc))


def test_openbf_bad_yaml_and_inlet(tmp_path):
    p = _write_openbf(tmp_path, _openbf_doc())
    (tmp_path / "in.dat").write_text("0 1\n0.5 x\n")
    with pytest.raises(ReaderError, match="not a number"):
        read_openbf(p)
    (tmp_path / "in.dat").write_text("0 1\n0 1\n0 1\n0 1\n0 1\n")
    with pytest.raises(ReaderError, match="increase strictly"):
        read_openbf(p)
    p.write_text("network: [unclosed")
    with pytest.raises(ReaderError, match="invalid YAML"):
        read_openbf(p)


# --- CSV (centrelines, lung points) -----------------------------------------------------


def test_centerlines_and_lung_points(colebank_dir):
    cl = read_centerlines(colebank_dir / "centerlines.csv")
    net = read_reference_network(colebank_dir / "inputs" / "normotensive")
    assert sorted(cl) == list(range(226))
    net3 = attach_centerlines(net, cl)
    # the data set's README: daughters start exactly where their parent ends
    for p, ds in net3.topology.junctions:
        for d in ds:
            np.testing.assert_allclose(net3.proximal[d], net3.distal[p], atol=1e-12)
    # arc length of the centreline matches Dimensions.txt to its 0.01 cm rounding
    arc = np.array([np.linalg.norm(np.diff(cl[v][0], axis=0), axis=1).sum() for v in range(226)])
    long = arc > 0.2
    assert np.max(np.abs(arc[long] - np.asarray(net.length)[long])) < 0.006
    pts = read_lung_points(colebank_dir / "lung_points.csv")
    assert pts.shape == (39184, 3)
    # all terminal ends lie inside the bounding box of the tissue
    ends = np.asarray(net3.distal)[list(net3.terminals)]
    assert np.all(ends >= pts.min(0) - 1) and np.all(ends <= pts.max(0) + 1)


def test_csv_fast_parse_equals_the_checked_path(tmp_path, monkeypatch):
    from cte_jax.io import colebank_csv

    hdr = "vessel_0based,point_index,x_mm,y_mm,z_mm,r_mm\n"
    p = tmp_path / "c.csv"
    files = {
        # contiguous vessels, an integral float index, spaces, a blank line: fast path
        "plain": hdr + "1,0,1.5,2,3,0.5\n1,1.0,1e-3, 2 ,3,0.25\n\n0,0,4,5,6,1\n0,1,7,8,9,2\n",
        # interleaved vessels are valid too (the checked path takes them)
        "interleaved": hdr + "0,0,1,2,3,1\n1,0,4,5,6,1\n0,1,7,8,9,1\n1,1,1,1,1,1\n",
    }
    for name, text in files.items():
        p.write_text(text)
        took_fast = colebank_csv._centerlines_fast(p) is not None
        assert took_fast == (name == "plain")
        fast = read_centerlines(p)
        with monkeypatch.context() as m:
            m.setattr(colebank_csv, "_centerlines_fast", lambda path: None)
            slow = read_centerlines(p)
        assert list(fast) == list(slow)
        for v in fast:
            assert np.array_equal(fast[v][0], slow[v][0]) and np.array_equal(fast[v][1], slow[v][1])
    q = tmp_path / "l.csv"
    q.write_text("x_mm,y_mm,z_mm\n0.1,2.25,-3e2\n4, 5 ,6\n")
    fast = read_lung_points(q)
    with monkeypatch.context() as m:
        m.setattr(colebank_csv, "_fast_numeric", lambda path, cols: None)
        slow = read_lung_points(q)
    assert fast.shape == (2, 3) and np.array_equal(fast, slow)


def test_csv_malformed(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("vessel,point_index,x_mm,y_mm,z_mm,r_mm\n")
    with pytest.raises(ReaderError, match="expected header"):
        read_centerlines(p)
    hdr = "vessel_0based,point_index,x_mm,y_mm,z_mm,r_mm\n"
    p.write_text(hdr + "0,0,1,2,3,1\n0,2,1,2,3,1\n")
    with pytest.raises(ReaderError, match="point_index 2, expected 1"):
        read_centerlines(p)
    p.write_text(hdr + "0,0,1,2,3,-1\n0,1,1,2,3,1\n")
    with pytest.raises(ReaderError, match="negative radius"):
        read_centerlines(p)
    p.write_text(hdr + "0,0,1,2,3,1\n")
    with pytest.raises(ReaderError, match="single"):
        read_centerlines(p)
    p.write_text(hdr + "0,0,1,2\n")
    with pytest.raises(ReaderError, match="columns"):
        read_centerlines(p)
    q = tmp_path / "l.csv"
    q.write_text("x_mm,y_mm,z_mm\n1,2,inf\n")
    with pytest.raises(ReaderError, match="not finite"):
        read_lung_points(q)
    net = sample_network()
    with pytest.raises(NetworkError, match="no centreline"):
        attach_centerlines(net, {0: (np.zeros((2, 3)), np.ones(2))})
