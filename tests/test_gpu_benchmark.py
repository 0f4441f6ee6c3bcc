"""`benchmarks/gpu.py` (issue 21 item 6): the whole search on one accelerator against
the CPU. Here it runs on the CPU: the machinery with a stand-in `bpa` (fast), and the
real command on the small network at tiny size (slow)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).parents[1]


def _gpu():
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "benchmarks" / "gpu.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


gpu = _gpu()


@pytest.fixture(autouse=True)
def _no_device_probe(request, monkeypatch):
    """The stand-in runs need no JAX device facts (a child process each); the slow
    test of the real command keeps them."""
    if "slow" not in request.keywords:
        monkeypatch.setattr(gpu, "device_facts", lambda: {"platform": "cpu", "kind": "stand-in"})

# A stand-in for `cte-jax bpa`: writes the files the benchmark reads; mPAP is a known
# function of the lesions (+ 1e-9 on the CPU); a chunk above LIMIT "runs out of memory".
FAKE = """
import json, os, sys
from pathlib import Path
a = sys.argv[1:]
get = lambda o: a[a.index(o) + 1]
out, combos = Path(get("--out")), Path(get("--combos"))
chunk = int(get("--chunk")) if "--chunk" in a else 2
cpu = os.environ.get("JAX_PLATFORMS") == "cpu"
if not cpu and chunk > {limit}:
    sys.exit("jaxlib.xla_extension.XlaRuntimeError: RESOURCE_EXHAUSTED: Out of memory")
rows = [ln.split(",") for ln in combos.read_text().splitlines()[1:] if ln.strip()]
out.mkdir(parents=True)
k = len(rows[0])
lines = ["treatment," + ",".join(f"lesion_{{i + 1}}" for i in range(k)) + ",mpap,ok,status"]
for t, r in enumerate(rows):
    mpap = 30.0 - sum(int(x) for x in r) + (1e-9 if cpu else 0.0)
    bad = not cpu and r == {poison}
    lines.append(f"{{t}}," + ",".join(r) + (",nan,0,1" if bad else f",{{mpap!r}},1,0"))
(out / "bpa_results.csv").write_text("\\n".join(lines) + "\\n")
n = len(rows)
s = {{"setup_s": 1.0, "n_failed": int(not cpu and {poison} in rows), "steps_per_period": 1024,
      "search": {{"compile_s": 2.0, "run_s": n / (50.0 if not cpu else 5.0),
                 "treatments_per_s": 50.0 if not cpu else 5.0, "n_devices": 2}}}}
(out / "summary.json").write_text(json.dumps(s))
"""


def _fake(tmp_path, limit=1000, poison=None):
    f = tmp_path / "fake_bpa.py"
    f.write_text(FAKE.format(limit=limit, poison=repr(poison)))
    return f


def _combos(tmp_path, rows):
    p = tmp_path / "combos.csv"
    gpu.write_combos(p, np.asarray(rows))
    return p


ROWS = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3], [0, 1, 4], [1, 3, 4], [2, 3, 4]]


def test_check_rows_spread_over_the_list_with_both_ends():
    assert gpu.check_rows(10, 3).tolist() == [0, 4, 9]  # round half to even: 4.5 → 4
    assert gpu.check_rows(4, 8).tolist() == [0, 1, 2, 3]
    assert gpu.check_rows(5, 0).size == 0


def test_compare_matches_rows_by_lesions_and_skips_failed_ones():
    dev = {"treatment": np.arange(3), "lesion_1": np.array([0, 0, 1]),
           "lesion_2": np.array([1, 2, 2]), "mpap": np.array([20.0, 21.0, np.nan]),
           "ffr_0": np.array([0.5, 0.6, np.nan]), "ok": np.array([True, True, False]),
           "status": np.array([0, 0, 1])}  # fmt: skip
    cpu = {"treatment": np.arange(3), "lesion_1": np.array([1, 0, 0]),
           "lesion_2": np.array([2, 2, 3]), "mpap": np.array([25.0, 21.25, 22.0]),
           "ffr_0": np.array([0.7, 0.5, 0.1]), "ok": np.array([True, True, True]),
           "status": np.array([0, 0, 0])}  # fmt: skip
    c = gpu.compare(dev, cpu)
    # row (0, 2) is compared; (1, 2) failed on the device; (0, 3) was not run there
    assert (c["rows_compared"], c["rows_failed"], c["rows_missing"]) == (1, 1, 1)
    assert c["max_abs_diff_mpap"] == pytest.approx(0.25)
    assert c["max_abs_diff"] == pytest.approx(0.25) and c["max_abs_diff_column"] == "mpap"
    assert c["per_column"]["ffr_0"] == pytest.approx(0.1)


def test_benchmark_halves_a_chunk_that_runs_out_of_memory(tmp_path):
    out = gpu.main(["--launcher", str(_fake(tmp_path, limit=2)), "--combos",
                    str(_combos(tmp_path, ROWS)), "--cpu-check", "3"])  # fmt: skip
    assert [t["chunk"] for t in out["device_tries"]] == [7, 4, 2]
    assert out["device_run"]["chunk"] == 2 and out["treatments"] == 7
    assert out["comparison"]["rows_compared"] == 3
    assert out["comparison"]["max_abs_diff_mpap"] == pytest.approx(1e-9, rel=1e-3)
    assert out["device_over_cpu_throughput"] == pytest.approx(10.0)


def test_failed_treatments_are_counted_not_compared(tmp_path):
    out = gpu.main(["--launcher", str(_fake(tmp_path, poison=["0", "1", "2"])), "--combos",
                    str(_combos(tmp_path, ROWS)), "--cpu-check", "2"])  # fmt: skip
    assert out["device_run"]["n_failed"] == 1
    assert out["comparison"]["rows_failed"] == 1 and out["comparison"]["rows_compared"] == 1


def test_a_failed_device_run_is_reported_as_failed(tmp_path, capsys):
    out = gpu.main(["--launcher", str(_fake(tmp_path, limit=0)), "--combos",
                    str(_combos(tmp_path, ROWS[:2]))])  # fmt: skip
    assert out["device_run"]["failed"] and "comparison" not in out
    assert [t["chunk"] for t in out["device_tries"]] == [2, 1]
    assert "device run FAILED" in capsys.readouterr().err


def test_argument_errors_and_no_overwrite(tmp_path, capsys):
    kept = tmp_path / "res.json"
    kept.write_text("mine")
    for argv, msg in ((["--json", str(kept)], "not overwriting"), (["--chunk", "0"], "≥ 1"),
                      (["--network", "x"], "--inflow"), (["--launcher", "nope.py"], "no such")):
        with pytest.raises(SystemExit):
            gpu.parse_args(argv)
        assert msg in capsys.readouterr().err
    assert kept.read_text() == "mine"
    out = tmp_path / "new.json"
    gpu.main(["--launcher", str(_fake(tmp_path)), "--combos", str(_combos(tmp_path, ROWS[:3])),
              "--cpu-check", "1", "--json", str(out)])  # fmt: skip
    assert json.loads(out.read_text())["treatments"] == 3


# ------------------------------------------------------------------ the real command (slow)

SMALL = """
import sys
sys.path.insert(0, {tests!r})
from test_bpa_physics import LESIONS, small_base
from cte_jax.inflow import parametric_inflow
from cte_jax.commands import sweep
from cte_jax.scenarios import Lesion
LESIONS5 = (*LESIONS, Lesion("web", 12, 0.009))
sweep._base = lambda args: (small_base(), LESIONS5, parametric_inflow(), "consistent")
from cte_jax.cli import entry
entry(sys.argv[1:])
"""


@pytest.mark.slow  # two small bpa runs: ≈ 1–2 min on 2 cores
def test_benchmark_runs_the_real_search_at_tiny_size(tmp_path):
    launcher = tmp_path / "small_bpa.py"
    launcher.write_text(SMALL.format(tests=str(Path(__file__).parent)))
    rows = [[0, 1], [1, 2], [2, 3], [0, 3], [0, 4], [1, 3]]
    out = gpu.main(["--launcher", str(launcher), "--k", "2", "--combos",
                    str(_combos(tmp_path, rows)), "--cpu-check", "3", "--bpa-args",
                    f"--dt {0.85 / 4096!r} --periods 1 --pre-max-periods 2"])  # fmt: skip
    d = out["device_run"]
    assert not d.get("failed"), d
    assert d["chunk"] == 6 and d["n_failed"] == 0 and out["treatments"] == 6
    assert d["run_s"] > 0 and d["compile_s"] > 0 and d["treatments_per_s"] > 0
    c = out["comparison"]
    assert c["rows_compared"] == 3 and c["rows_failed"] == 0
    # the same program on the same CPU, batched 6 wide vs the CPU run's chunks: the
    # metrics agree to rounding (mPAP in mmHg)
    assert c["max_abs_diff_mpap"] < 1e-8, c
    assert np.isfinite(c["max_abs_diff"])
    assert out["cpu_run"]["n_failed"] == 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
