"""`coalenv bench` and the worst-case option on the command line."""

import json

import numpy as np
import pytest

from agents.cli import main


def test_bench_writes_a_consistent_table(tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(
        ["bench", "--sizes", "2,3", "--design-sizes", "2", "--ppo-steps", "0", "--env-steps", "50"]
        + ["--repeats", "1", "--out", str(out), "--cache-dir", str(tmp_path / "c")]
    )
    assert rc == 0
    doc = json.loads((out / "scaling.json").read_text())
    r2, r3 = doc["rows"]
    assert (r2["n_cars"], r2["topologies"], r3["topologies"]) == (2, 2, 4)
    d = r2["design"]
    assert d["certified"] == 2 and not d["dropped"]
    assert d["per_topology_s"] == pytest.approx(d["design_s"] / 2)
    assert "design" not in r3  # only the design sizes are designed from scratch
    assert set(r2["decision_s"]) == {"box", "ellipsoid"} and r2["env_steps_per_s"] > 0
    md = (out / "scaling.md").read_text()
    assert f"| 2 | 2 | 2 | {d['design_s']:.1f} |" in md
    assert (out / "scaling.png").stat().st_size > 0


def test_bench_rejects_sizes_out_of_range(tmp_path, capsys):
    assert main(["bench", "--sizes", "11", "--out", str(tmp_path)]) == 2
    assert "expected N in [2, 10]" in capsys.readouterr().err


def test_reproduce_with_the_ellipsoid_rule(tmp_path, capsys):
    box, ell = tmp_path / "b.json", tmp_path / "e.json"
    assert main(["reproduce", "--json", str(box)]) == 0
    assert main(["reproduce", "--worst-case", "ellipsoid", "--json", str(ell)]) == 0
    b = json.loads(box.read_text())["schemes"]
    e = json.loads(ell.read_text())["schemes"]
    assert b["centralized"] == e["centralized"]  # the fixed schemes do not switch
    # the ellipsoid bound is tighter: it never pays for more links than the box at the paper's start
    assert e["coalitional"]["comm"] <= b["coalitional"]["comm"]
    assert e["coalitional"]["topologies"] != b["coalitional"]["topologies"]


def test_evaluate_names_the_worst_case(tmp_path):
    from agents.common import RunConfig
    from agents.evaluate import evaluate

    doc = evaluate(["lmi", "lmi:box", "lmi:ellipsoid"], RunConfig(), episodes=3, seed=0)
    pol = doc["policies"]
    np.testing.assert_array_equal(
        [e["total"] for e in pol["lmi"]["per_episode"]], [e["total"] for e in pol["lmi:box"]["per_episode"]]
    )  # auto is the box at N = 4
    with pytest.raises(ValueError, match="lmi:ellipsoid"):
        evaluate(["lmi:sphere"], RunConfig(), episodes=1)


def test_the_fresh_design_process_works_in_the_callers_folder(tmp_path, monkeypatch):
    """The design of a design size runs in a new interpreter that shares this process' working
    directory and import path: a relative --cache-dir is the same folder for both."""
    from pathlib import Path

    from agents.bench import run_bench
    from coalenv import DesignOptions, PlatoonConfig
    from coalenv.gains import cache_path

    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    res = run_bench(
        [2], [2], Path("res"), processes=1, repeats=1, ppo_steps=0, env_steps=10, cache_dir=Path("c"), progress=False
    )
    assert res["rows"][0]["design"]["certified"] == 2
    # the child saved its table under ./c of this folder (where the other columns then read it)
    saved = cache_path(PlatoonConfig(n_cars=2), DesignOptions(processes=1))
    assert saved.is_file() and tmp_path / "c" in saved.resolve().parents
    assert not (repo / "c").exists()
