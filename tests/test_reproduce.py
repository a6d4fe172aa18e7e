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


def test_independent_loop_gives_the_same_costs(paper_table, reproduction):
    """A loop written here from the paper's equations, not the package's simulator."""
    from coalenv.experiment import paper_initial_condition
    from coalenv.model import plant
    from coalenv.topology import masks

    p = plant(paper_table.config)
    x, xhat = paper_initial_condition()
    u = np.zeros(4)
    for scheme, mask in (("centralized", 7), ("decentralized", 0)):
        g = paper_table[mask]
        mk = masks(mask, paper_table.config)
        a_l, b_l = p.A * mk["A"], p.B * mk["B"]
        xx, xh, uu = x.copy(), xhat.copy(), u.copy()
        jx = je = 0.0
        for _ in range(2000):
            e = xh - xx
            jx += xx @ xx + 0.1 * uu @ uu
            je += 0.1 * e @ e
            y = p.C @ xx
            xx, xh, uu = (
                p.A @ xx + p.B @ uu,
                a_l @ xh + b_l @ uu + g.L @ (y - p.C @ xh),
                g.Kx @ xh + g.Ku @ uu,
            )
        doc = reproduction[0]["schemes"][scheme]
        assert doc["J_x"] == pytest.approx(jx, rel=1e-12)
        assert doc["J_e"] == pytest.approx(je, rel=1e-12)


def test_error_bound_holds_along_the_runs(paper_table):
    """The true error stays in the ellipsoid the agents track: eᵀ𝐏e ≤ ρ at every step."""
    from coalenv.experiment import reproduce
    from coalenv.model import observer_matrix

    pb = observer_matrix(paper_table.config)
    for tr in reproduce(paper_table).values():
        ee = np.einsum("ki,ij,kj->k", tr.E, pb, tr.E)
        assert np.all(ee <= tr.rho * (1 + 1e-9) + 1e-12)
        assert tr.rho[0] == pytest.approx(400.0)


def test_per_candidate_rho_keeps_every_link(paper_table):
    from coalenv.experiment import lmi_chooser, paper_initial_condition, run_closed_loop

    x0, xhat0 = paper_initial_condition()
    chooser = lmi_chooser(paper_table, rho_mode="per_candidate")
    first = run_closed_loop(paper_table, chooser, x0, xhat0, 2000)
    again = run_closed_loop(paper_table, chooser, x0, xhat0, 2000)  # the chooser resets at k = 0
    assert first.topologies == [7] * 20 and again.topologies == first.topologies
    with pytest.raises(ValueError, match="rho_mode"):
        lmi_chooser(paper_table, rho_mode="both")


@pytest.mark.parametrize("horizon", ["0", "-1", "0.004", "nan", "inf"])
def test_bad_horizon_is_a_clear_error(horizon, capsys):
    assert main(["reproduce", "--horizon", horizon]) == 2
    assert "horizon: expected a finite value >= Ts" in capsys.readouterr().err


def test_bad_run_inputs(paper_table):
    from coalenv.experiment import fixed_chooser, paper_initial_condition, run_closed_loop, run_periods

    x0, xhat0 = paper_initial_condition()
    ch = fixed_chooser(7)
    with pytest.raises(ValueError, match=r"x0: expected a finite array of shape \(12,\)"):
        run_periods(paper_table, ch, x0[:5], xhat0, 3)
    with pytest.raises(ValueError, match="n_periods: expected an integer >= 1"):
        run_periods(paper_table, ch, x0, xhat0, 0)
    with pytest.raises(ValueError, match="horizon_steps"):
        run_closed_loop(paper_table, ch, x0, xhat0, 0)
    with pytest.raises(ValueError, match="u0"):
        run_closed_loop(paper_table, ch, x0, xhat0, 10, u0=[np.nan] * 4)
    with pytest.raises(ValueError, match="rho0"):
        run_closed_loop(paper_table, ch, x0, xhat0, 10, rho0=-1.0)


def test_free_links_do_not_crash_the_report(tmp_path, capsys):
    cfg = tmp_path / "free.json"
    cfg.write_text(json.dumps({"link_cost": 0.0}))
    assert main(["reproduce", "--config", str(cfg), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    assert "[MISS] comm(coal) < 25% of comm(cen): nan" in out
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["schemes"]["centralized"]["comm"] == 0.0


def test_null_field_in_config_file(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"tau": None}))
    assert main(["design", "--config", str(cfg)]) == 2
    assert "tau: expected a number" in capsys.readouterr().err
