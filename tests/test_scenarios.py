"""Scenario builder: reproduces the reference driver's inputs for cases a–d."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cte_jax.io import read_reference_inputs, read_reference_network
from cte_jax.scenarios import SCENARIOS, Lesion, build_case, read_lesions, validate_lesions


@pytest.fixture(scope="module")
def base_and_lesions(request):
    from conftest import COLEBANK, require

    require(COLEBANK)
    base = read_reference_network(COLEBANK / "inputs" / "normotensive")
    return base, read_lesions(COLEBANK / "lesions.csv"), COLEBANK


def _meta_ids(text: str, key: str) -> list[int]:
    m = re.search(key + r" \[([^\]]*)\]", text)
    return sorted(int(x) - 1 for x in m.group(1).split()) if m else []


@pytest.mark.parametrize("case", ["a", "b", "c", "d"])
def test_builder_reproduces_reference_inputs(base_and_lesions, case):
    base, lesions, root = base_and_lesions
    built = build_case(base, case, lesions)
    ref = read_reference_inputs(root / "inputs" / f"case_{case}")
    net, rnet = built.network, ref.network
    assert net.topology.daughters == rnet.topology.daughters
    assert net.terminals == rnet.terminals
    # lengths: the driver prints 3 decimals (web halves 0.5125 -> 0.513)
    np.testing.assert_allclose(net.length, rnet.length, atol=5e-4 + 1e-12)
    # radii: exact after the file's rounding to 3 decimals
    np.testing.assert_array_equal(np.round(np.asarray(net.radius), 3), rnet.radius)
    assert [v for v, _, _ in built.rings] == [x.vessel for x in ref.ring_lesions]
    assert set(ref.ring_junctions) == {v for v, _, _ in built.rings}
    np.testing.assert_allclose(
        [s for _, s, _ in built.rings], [x.severity for x in ref.ring_lesions]
    )
    np.testing.assert_allclose([ls for _, _, ls in built.rings], [x.length for x in ref.ring_lesions],
                               atol=5e-4)  # fmt: skip
    assert [v for v, _, _ in built.webs] == [x.vessel for x in ref.web_lesions]
    np.testing.assert_allclose([k for _, k, _ in built.webs], [x.k_perm for x in ref.web_lesions])
    np.testing.assert_allclose([lw for _, _, lw in built.webs], [x.length for x in ref.web_lesions],
                               atol=5e-4)  # fmt: skip
    # the downstream set: 111 vessels, 74 of them terminals (DESIGN.md §6)
    assert len(built.downstream) == 111
    assert len(set(built.downstream) & set(net.terminals)) == 74
    if ref.stiff:  # cases b-d list the downstream set in stiff.txt
        assert sorted(built.downstream) == sorted(s.vessel for s in ref.stiff)
        assert all(s.r_min == built.trees.r_min and s.alpha == built.trees.alpha for s in ref.stiff)
    meta = (root / "inputs" / f"case_{case}" / "driver_meta.txt").read_text()
    assert sorted(built.narrowed) == _meta_ids(meta, "ids_narrow_1based")
    assert sorted(built.widened) == _meta_ids(meta, "ids_widen_1based")
    # global parameters as the driver passes them (pars.txt)
    p = ref.parameters
    assert (p["f1"], p["f2"], p["f3"]) == built.parameters.k_la
    assert (p["fs1"], p["fs2"], p["fs3"]) == built.parameters.k_sa
    assert p["Z0"] == built.parameters.z_trm


def test_stiffness_and_tree_assignment_case_b(base_and_lesions):
    base, lesions, _ = base_and_lesions
    c = build_case(base, "b", lesions)
    down = set(c.downstream)
    les = set(c.lesion_vessels)
    for v in range(c.network.n_vessels):
        expected = 8e4 * (10 if v in les else 2 if v in down else 1)
        assert c.k3[v] == expected, v
    for i, t in enumerate(c.network.terminals):
        assert c.trees.z_trm[i] == (1e8 if t in down else 1e6)
        assert c.trees.k3[i] == (1.6e7 if t in down else 1.6e6)
    ehr = np.asarray(c.stiffness())
    r = np.asarray(c.network.radius)
    np.testing.assert_allclose(ehr, 2.5e6 * np.exp(-20 * r) + c.k3)


def test_table2_values():
    assert SCENARIOS["d"].k_la == (1.0e7, -10.0, 2.0e5)
    assert SCENARIOS["c"].z_trm == 1e7 and SCENARIOS["b"].downstream_z_trm == 1e8
    assert SCENARIOS["normotensive"].lesions is False


def test_normotensive_case_is_the_base(base_and_lesions):
    base, lesions, _ = base_and_lesions
    c = build_case(base, "normotensive", lesions)
    assert c.network.topology.daughters == base.topology.daughters
    np.testing.assert_array_equal(c.network.radius, base.radius)
    assert c.rings == () and c.webs == () and c.downstream == ()


def _toy():
    from cte_jax import Network

    return Network.build([3, 2, 2, 1, 1], [1, 0.5, 0.5, 0.3, 0.3], [[1, 2], [3, 4], [], [], []])


@pytest.mark.parametrize(
    ("lesion", "match"),
    [
        (Lesion("ring", 9, 0.9), "not in the"),
        (Lesion("ring", 2, 0.9), "is a terminal"),
        (Lesion("ring", 1, 1.0), r"outside \[0, 1\)"),
        (Lesion("ring", 1, -0.1), r"outside \[0, 1\)"),
        (Lesion("web", 2, 0.0), "must be positive"),
        (Lesion("ring", 1, 0.5, length=5.0), "≥ vessel length"),
        (Lesion("blob", 1, 0.5), "kind"),  # type: ignore[arg-type]
    ],
)
def test_bad_lesions_rejected(lesion, match):
    with pytest.raises(ValueError, match=match):
        validate_lesions(_toy(), [lesion])
    with pytest.raises(ValueError, match=match):
        build_case(_toy(), "a", [lesion])


def test_duplicate_lesion_and_unknown_scenario():
    with pytest.raises(ValueError, match="already has lesion"):
        build_case(_toy(), "a", [Lesion("web", 2, 0.01), Lesion("ring", 2, 0.5)])
    with pytest.raises(ValueError, match="unknown scenario"):
        build_case(_toy(), "z", [])


def test_web_split_renumbers(tmp_path):
    c = build_case(_toy(), "a", [Lesion("web", 1, 0.009)])
    assert c.network.n_vessels == 6
    assert c.first_of == (0, 1, 3, 4, 5) and c.last_of == (0, 2, 3, 4, 5)
    assert c.network.topology.daughters[1] == (2,) and c.network.topology.daughters[2] == (4, 5)
    assert c.downstream == (4, 5)
    assert c.webs == ((1, 0.009, 1.0),)
    np.testing.assert_allclose(c.network.length[1:3], [0.5, 0.5])


def test_read_lesions_formats(tmp_path):
    p = tmp_path / "l.csv"
    p.write_text("type,vessel,value,length\nring,1,0.9,\nweb,2,0.009,0.4\n")
    assert read_lesions(p) == (Lesion("ring", 1, 0.9, None), Lesion("web", 2, 0.009, 0.4))
    p.write_text("type,vessel,value\nplug,1,0.9\n")
    with pytest.raises(ValueError, match="must be 'ring' or 'web'"):
        read_lesions(p)
    p.write_text("kind,v\n")
    with pytest.raises(ValueError, match="expected a header"):
        read_lesions(p)
    p.write_text("type,vessel,value\nring,x,0.9\n")
    with pytest.raises(ValueError, match="not a number"):
        read_lesions(p)
