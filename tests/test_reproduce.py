import json

import numpy as np
import pytest

from coalenv import PlatoonConfig
from coalenv.cli import main
from coalenv.topology import PAPER_NAMES


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    assert main(["reproduce", "--json", str(out / "r.json"), "--plots", str(out / "plots")]) == 0
    return json.loads((out / "r.json").read_text()), out


def test_json_shape(reproduction):
    doc, _ = reproduction
    assert set(doc) == {"horizon_steps", "schemes"} and doc["horizon_steps"] == 2000
    assert set(doc["schemes"]) == {"coalitional", "centralized", "decentralized"}
    for s in doc["schemes"].values():
        assert set(s) == {"J_x", "J_e", "comm", "links_mean", "topologies"}
        assert len(s["topologies"]) == 20 and all(isinstance(m, int) for m in s["topologies"])
    assert doc["schemes"]["centralized"]["topologies"] == [7] * 20
    assert doc["schemes"]["decentralized"]["topologies"] == [0] * 20


def test_paper_match_targets(reproduction):
    s = reproduction[0]["schemes"]
    co, ce, de = s["coalitional"], s["centralized"], s["decentralized"]
    assert ce["J_x"] <= co["J_x"] < de["J_x"]
    assert 1.40 <= de["J_x"] / ce["J_x"] <= 1.70
    assert co["J_x"] / ce["J_x"] <= 1.03
    assert abs(ce["J_x"] / 1.46e4 - 1) <= 0.15
    assert co["comm"] < 0.25 * ce["comm"]
    assert co["J_e"] <= de["J_e"]


def test_costs_are_consistent(reproduction):
    """comm and links_mean follow from the topology sequence (independent recount)."""
    s = reproduction[0]["schemes"]
    cfg = PlatoonConfig.paper()
    for v in s.values():
        links = [bin(m).count("1") for m in v["topologies"]]
        assert v["comm"] == pytest.approx(cfg.link_cost * cfg.period_steps * sum(links))
        assert v["links_mean"] == pytest.approx(np.mean(links))
    assert s["centralized"]["comm"] == pytest.approx(2.4 * 3 * 2000)
    # the switcher starts with every link and ends decentralized once the cars settle
    seq = s["coalitional"]["topologies"]
    assert seq[0] == PAPER_NAMES["Λ7"] and seq[-1] == PAPER_NAMES["Λ0"]


def test_figures_written(reproduction):
    _, out = reproduction
    for name in ("distance_error", "relative_speed", "acceleration", "topologies"):
        p = out / "plots" / f"{name}.png"
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_design_command_on_a_small_config(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"n_cars": 2}))
    rc = main(
        [
            "design",
            "--config",
            str(cfg),
            "--out",
            str(tmp_path / "t.npz"),
            "--json",
            str(tmp_path / "d.json"),
            "--processes",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "2/2 topologies certified" in text and "Solved/Solved/Solved" in text
    doc = json.loads((tmp_path / "d.json").read_text())
    assert set(doc["topologies"]) == {"0", "1"} and doc["dropped"] == {}
    assert main(["reproduce", "--config", str(cfg)]) == 2  # the paper's IC needs N = 4
    assert "N = 4" in capsys.readouterr().err


def test_bad_config_file_is_a_clear_error(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"n_car": 2}))
    assert main(["design", "--config", str(cfg)]) == 2
    assert "unknown key(s) ['n_car']" in capsys.readouterr().err


def test_runs_stay_inside_the_observer_box(paper_table):
    """The observer certificate assumes ω ∈ V_o; the paper's runs must respect it."""
    from coalenv.experiment import omega_box_report, reproduce

    res = reproduce(paper_table)
    ok, text = omega_box_report(res, paper_table.config)
    assert ok, text
    a_peak = max(np.abs(tr.X[:, 2::3]).max() for tr in res.values())
    assert 4.5 <= a_peak <= paper_table.config.omega_bound_state[2]
