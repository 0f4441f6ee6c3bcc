"""The `cte-jax` command line: summaries, JSON keys, atomic output, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cte_jax.cli import main


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_lists_every_command():
    proc = subprocess.run(
        [sys.executable, "-m", "cte_jax.cli", "--help"], capture_output=True, text=True, check=True
    )
    for name in ("network", "tree"):
        assert name in proc.stdout
    assert "e.g. cte-jax" in proc.stdout


def test_network_builtin_json(capsys):
    code, out, _ = run_cli(capsys, "network", "--json")
    assert code == 0
    s = json.loads(out)
    for key in ("n_vessels", "n_terminals", "n_bifurcations", "n_trifurcations", "total_volume_ml"):
        assert key in s
    assert 150 <= s["n_vessels"] <= 300


def test_network_reference_json(capsys, colebank_dir):
    code, out, _ = run_cli(
        capsys, "network", "--network", str(colebank_dir / "inputs" / "normotensive"), "--json"
    )
    s = json.loads(out)
    assert code == 0
    assert (s["n_vessels"], s["n_terminals"], s["n_bifurcations"], s["n_trifurcations"]) == (
        226, 114, 111, 1,
    )  # fmt: skip


def test_network_out_dir_round_trips(capsys, tmp_path, boileau_dir):
    out = tmp_path / "res"
    code, _, _ = run_cli(
        capsys, "network", "--network", str(boileau_dir / "ibif" / "ibif.yaml"), "--out", str(out)
    )
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["n_vessels"] == 3
    code, out2, _ = run_cli(capsys, "network", "--network", str(out / "network"), "--json")
    assert json.loads(out2)["n_vessels"] == 3


def test_errors_are_one_line_and_nonzero(capsys, tmp_path):
    code, out, err = run_cli(capsys, "network", "--network", str(tmp_path / "missing"))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and "no such file" in err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "Dimensions.txt").write_text("1 -0.5 -0.5\n")
    code, _, err = run_cli(capsys, "network", "--network", str(bad), "--out", str(tmp_path / "o"))
    assert code == 1 and "non-positive radius" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".o")] == []


def test_tree_json_keys(capsys):
    code, out, _ = run_cli(
        capsys, "tree", "--r-root", "0.13", "--harmonics", "5", "--convention", "colebank2021",
        "--json",
    )  # fmt: skip
    assert code == 0
    r = json.loads(out)
    for key in ("harmonic", "omega_rad_s", "re", "im", "n_segments", "alpha_max", "beta_max"):
        assert key in r
    assert r["harmonic"] == [0, 1, 2, 3, 4] and len(r["re"]) == 5
    assert r["im"][0] == pytest.approx(0.0, abs=1e-9)


def test_tree_bad_arguments(capsys):
    code, _, err = run_cli(capsys, "tree", "--r-root", "-1")
    assert code == 1 and "--r-root must be positive" in err
    code, _, err = run_cli(capsys, "tree", "--alpha", "0.5", "--beta", "0.7")
    assert code == 1 and "beta" in err


def test_tree_cli_matches_reference(capsys, reference_dir):
    import numpy as np

    ref = np.load(reference_dir / "tree" / "normotensive_root_impedance.npz")
    i = int(np.flatnonzero(np.isclose(ref["r_root_cm"], 0.13))[0])
    code, out, _ = run_cli(
        capsys, "tree", "--r-root", "0.13", "--harmonics", "6", "--convention", "colebank2021",
        "--json",
    )  # fmt: skip
    r = json.loads(out)
    z = np.asarray(r["re"]) + 1j * np.asarray(r["im"])
    np.testing.assert_allclose(z, ref["Z_low"][i, :6], rtol=1e-6)
    assert (r["n_segments"], r["alpha_max"], r["beta_max"]) == (
        ref["n_tree_vessels"][i], ref["alpha_max"][i], ref["beta_max"][i],
    )  # fmt: skip


def test_every_help_example_parses_and_names_files_that_exist():
    """The example of each command's --help parses as written, and every file it names
    (a path with a suffix, other than the outputs) is in the repository."""
    import shlex
    from pathlib import Path

    from cte_jax.cli import COMMANDS, _load, build_parser

    root = Path(__file__).resolve().parents[1]
    parser = build_parser()
    for name in COMMANDS:
        argv = shlex.split(_load(name).EXAMPLE)
        assert argv[:2] == ["cte-jax", name], argv
        args = parser.parse_args(argv[1:])
        for opt in ("targets", "combos", "lesions", "inflow"):
            f = getattr(args, opt, None)
            if f is not None and not f.startswith("../shared/"):
                assert (root / f).is_file(), f"{name}: --{opt} {f} is not shipped"


def test_shipped_targets_file_is_read():
    from pathlib import Path

    from cte_jax.commands.infer import read_targets
    from cte_jax.sensitivity import TARGET_NAMES

    meas, params = read_targets(Path(__file__).resolve().parents[1] / "examples" / "targets_case_d.json")
    assert set(meas) <= set(TARGET_NAMES) and params == {}
    assert all(float(sigma) > 0 for _, sigma in meas.values())


def test_shipped_nuts_targets_file_has_proper_priors():
    """`examples/targets_case_d_nuts.json` (docs/posterior.md's example) gives every
    sampled parameter a proper prior: the sampler's own check accepts it."""
    from pathlib import Path

    import numpy as np

    from cte_jax.commands.infer import read_targets
    from cte_jax.sensitivity import TARGET_NAMES, default_bounds
    from cte_jax.treatment.posterior import Prior, resolve_priors

    path = Path(__file__).resolve().parents[1] / "examples" / "targets_case_d_nuts.json"
    meas, params = read_targets(path)
    assert set(meas) <= set(TARGET_NAMES)
    names = ["z_trm[downstream]", "z_trm[other]", "k3_sa[downstream]", "k3_sa[other]"]
    assert sorted(params) == sorted(names)
    priors = [params[n]["prior"] for n in names]  # read_targets parses them
    assert all(isinstance(p, Prior) for p in priors)
    bounds = [default_bounds(n, 1.0) for n in names]
    _, lo, hi = resolve_priors(priors, [b[0] for b in bounds], [b[1] for b in bounds], 4)
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo > 0)
