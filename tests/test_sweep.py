"""`coalenv sweep`: spec validation, a tiny sweep on a local 2-worker Ray, retries, resume, bad addresses."""

import csv
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
ray = pytest.importorskip("ray")

from agents import sweep as sw  # noqa: E402
from agents.cli import main  # noqa: E402
from coalenv.config import ConfigError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: A trial of about a second: 256 PPO steps, 3 held-out episodes of 5 s.
TINY_TRIAL = {
    "algo": "ppo",
    "timesteps": 256,
    "n_envs": 2,
    "hyperparams": {"ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}},
    "eval_episodes": 3,
    "policies": ["lmi"],
    "plots": False,
    "env": {"horizon_s": 5.0},
}


def spec(**grid):
    return {"name": "t", "trial": dict(TINY_TRIAL), "grid": grid}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance with 2 CPUs for the module (a sweep uses it as it is)."""
    # the trial hooks below are sent to the workers by value: they cannot import this module
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


# ------------------------------------------------------------------ validation, before any trial


@pytest.mark.parametrize(
    "change,match",
    [
        ({"gird": {"seed": [0]}}, r"unknown key 'gird'; did you mean 'grid'\?"),
        ({"grid": {"link_cots": [1.0]}}, r"unknown grid key 'link_cots'; did you mean 'link_cost'\?"),
        (
            {"grid": {"link_cost": [2.4, -1.0]}},
            r"sweep spec: grid trial \(link_cost=-1\.0\): link_cost: expected a value >= 0 but found -1\.0",
        ),
        ({"grid": {"n_cars": [2, 0]}}, r"n_cars: expected an integer >= 1 but found 0"),
        ({"grid": {"seed": [0, -1]}}, r"seed: expected an integer in \[0, \d+\] but found -1"),
        ({"grid": {"period_steps": [100, 1.5]}}, r"period_steps: expected an integer >= 1 but found 1\.5"),
        ({"grid": {"noise": [0.0, -0.1]}}, r"process_noise: expected a finite value >= 0 but found -0\.1"),
        ({"grid": {"algo": ["ppp"]}}, r"algo: expected one of .* but found 'ppp'; did you mean 'ppo'\?"),
        ({"grid": {"seed": [0, 0]}}, r"grid\.seed: value 0 is given twice"),
        ({"trial": {**TINY_TRIAL, "timestep": 5}}, r"unknown trial key 'timestep'; did you mean 'timesteps'\?"),
        ({"trial": {**TINY_TRIAL, "eval_episodes": 0}}, r"eval_episodes: expected an integer >= 1 but found 0"),
        ({"trial": {**TINY_TRIAL, "env": {"horizon": 5}}}, r"unknown trial\.env key 'horizon'; did you mean"),
        ({"trial": {**TINY_TRIAL, "hyperparams": {"ppo": {"n_step": 8}}}}, r"unknown hyperparameter.*'n_steps'"),
        (
            {"search": {"num_samples": 2, "space": {"link_cost": {"uniform": [-1.0, 3.0]}}}},
            r"search\.space\.link_cost\.uniform\.0: link_cost: expected a value >= 0",
        ),
        ({"search": {"num_samples": 0, "space": {"n_cars": {"randint": [2, 3]}}}}, r"num_samples: expected an integer"),
        ({"grid": {"noise": [0.0]}, "search": {"space": {"process_noise": {"choice": [0.1]}}}}, r"sweep either"),
        ({"metric": "cost"}, r"metric: expected one of"),
        (
            {"search": {"engine": "randm", "space": {"n_cars": {"randint": [2, 3]}}}},
            r"search\.engine: expected one of \['random'\] but found 'randm'; did you mean 'random'\?",
        ),
        (
            {"search": {"engine": "tune", "space": {"n_cars": {"randint": [2, 3]}}}},
            r"search\.engine: expected one of \['random'\] but found 'tune'; sweeps run their trials as Ray tasks",
        ),
        (
            # a choice that no sample draws is checked too (one sample, seed 0, draws ppo)
            {
                "search": {"num_samples": 1, "seed": 0, "space": {"algo": {"choice": ["ppo", "dqn"]}}},
                "trial": {**TINY_TRIAL, "hyperparams": {"dqn": {"n_step": 8}}},
            },
            r"unknown hyperparameter",
        ),
        (
            {"search": {"engine": "random", "space": {"n_cars": {"randint": [2, 3]}}, "sede": 1}},
            r"unknown search key 'sede'",
        ),
    ],
)
def test_bad_specs_are_errors_before_any_trial(tmp_path, monkeypatch, change, match):
    def no_ray(*a, **k):
        raise AssertionError("Ray was started for an invalid spec")

    monkeypatch.setattr(sw.engine, "ray_session", no_ray)  # where run_sweep finds it
    s = {**spec(seed=[0, 1]), **change}
    with pytest.raises(ConfigError, match=match):
        sw.run_sweep(s, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_spec_file_errors_name_the_file_and_the_cli_exits_2(tmp_path, capsys):
    p = tmp_path / "bad.yml"
    p.write_text(yaml.safe_dump({**spec(link_cost=[-2.0])}))
    assert main(["sweep", "--spec", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "link_cost: expected a value >= 0 but found -2.0" in err
    assert not (tmp_path / "o").exists()


def test_trial_ids_are_deterministic_and_search_samples_are_seeded():
    s = {
        **spec(seed=[0, 1]),
        "search": {
            "num_samples": 5,
            "seed": 3,
            "space": {
                "link_cost": {"loguniform": [0.5, 5.0]},
                "period_steps": {"choice": [50, 100]},
                "n_cars": {"randint": [2, 3]},
            },
        },
    }
    a, b = sw.load_sweep(s), sw.load_sweep(s)
    assert [t.id for t in a.trials] == [t.id for t in b.trials]
    assert len(a.trials) == 10 and len({t.id for t in a.trials}) == 10
    assert a.swept == ["seed", "link_cost", "period_steps", "n_cars"]
    for t in a.trials:
        assert 0.5 <= t.params["link_cost"] < 5.0 and t.params["period_steps"] in (50, 100)
        assert t.params["n_cars"] in (2, 3)
        assert t.run["platoon"]["link_cost"] == t.params["link_cost"]  # the sample reaches the platoon
    other = sw.load_sweep({**s, "search": {**s["search"], "seed": 4}})
    assert [t.params for t in other.trials] != [t.params for t in a.trials]
    # a change of a trial default is another trial: resume would not reuse the old result
    longer = sw.load_sweep({**s, "trial": {**TINY_TRIAL, "timesteps": 512}})
    assert not {t.id for t in longer.trials} & {t.id for t in a.trials}
    few = sw.load_sweep({**s, "search": {"num_samples": 10, "space": {"period_steps": {"choice": [50, 100]}}}})
    assert sorted(t.params["period_steps"] for t in few.trials) == [50, 50, 100, 100]  # x 2 seeds, once each
    assert few.notes == ["search: 10 samples gave 2 distinct points; each is run once"]
    noisy = sw.load_sweep(spec(noise=[0.02]))
    assert noisy.trials[0].run["env"]["process_noise"] == noisy.trials[0].run["env"]["measurement_noise"] == 0.02


def test_the_random_search_draws_what_its_docstring_says():
    space = {
        "link_cost": ("loguniform", [0.5, 5.0]),
        "n_cars": ("randint", [2, 3]),
        "period_steps": ("choice", [50, 100, 200]),
        "noise": ("uniform", [0.0, 0.1]),
    }
    pts = sw.sample_space(space, 400, 7)
    assert pts == sw.sample_space(space, 400, 7)
    # an independent recomputation: the variables in the order of the space, point after point
    rng = np.random.default_rng([sw.SEARCH_TAG, 7])
    for p in pts[:20]:
        c = math.exp(rng.uniform(math.log(0.5), math.log(5.0)))
        n = int(rng.integers(2, 4))  # low..high inclusive
        k = [50, 100, 200][int(rng.integers(3))]
        u = rng.uniform(0.0, 0.1)
        assert p == {"link_cost": float(f"{c:.6g}"), "n_cars": n, "period_steps": k, "noise": float(f"{u:.6g}")}
    assert {p["n_cars"] for p in pts} == {2, 3} and all(type(p["n_cars"]) is int for p in pts)
    assert {p["period_steps"] for p in pts} == {50, 100, 200}
    costs = np.array([p["link_cost"] for p in pts])
    assert costs.min() >= 0.5 and costs.max() < 5.0
    # log-uniform: half of the points below the geometric mean of the bounds, not the arithmetic one
    assert abs(np.mean(costs < math.sqrt(0.5 * 5.0)) - 0.5) < 0.08
    assert abs(np.mean([p["noise"] for p in pts]) - 0.05) < 0.01


# ------------------------------------------------------------------ a real tiny sweep on 2 workers


def test_tiny_sweep_on_two_local_workers(tmp_path, local_ray):
    out = tmp_path / "sw"
    res = sw.run_sweep(spec(seed=[0, 1], n_cars=[2, 4]), out)
    assert not res.failed and len(res.results) == 4 and len(res.ran) == 4
    # the trials ran side by side on two workers
    spans = [(r["timings"][0]["start"], r["timings"][0]["end"], r["pid"]) for r in res.results.values()]
    assert len({p for *_, p in spans}) == 2
    assert any(a[0] < b[1] and b[0] < a[1] for i, a in enumerate(spans) for b in spans[i + 1 :])
    # each result names the Ray node that ran it: here the one local node
    assert {r["node"] for r in res.results.values()} == {ray.get_runtime_context().get_node_id()}
    for tid, r in res.results.items():
        folder = out / "trials" / tid
        for name in ("train/model.zip", "train/config.yml", "train/args.yml", "train/command.txt"):
            assert (folder / name).exists(), name
        args = yaml.safe_load((folder / "train/args.yml").read_text())
        assert args["seed"] == r["params"]["seed"] and args["timesteps"] == 256
        cfg = yaml.safe_load((folder / "train/config.yml").read_text())
        assert cfg["platoon"]["n_cars"] == r["params"]["n_cars"]
        # result.json carries evaluate's number, which is the mean of its per-episode CSV
        doc = json.loads((folder / "evaluate/eval.json").read_text())
        assert r["metrics"]["total"] == doc["policies"]["ppo:train"]["total"]["mean"]
        with open(folder / "evaluate/eval.csv") as fh:
            rows = [row for row in csv.DictReader(fh) if row["policy"] == "ppo:train"]
        assert len(rows) == 3
        assert r["metrics"]["total"] == pytest.approx(np.mean([float(x["total"]) for x in rows]), rel=1e-12)
        assert (folder / "evaluate/eval.md").exists()
        assert "coalenv evaluate --policies ./train,lmi" in (folder / "commands.txt").read_text()
    # the table: mean ± std across the two seeds of each platoon size
    with open(out / "results.csv") as fh:
        table = {int(row["n_cars"]): row for row in csv.DictReader(fh)}
    assert sorted(table) == [2, 4]
    for n, row in table.items():
        totals = [r["metrics"]["total"] for r in res.results.values() if r["params"]["n_cars"] == n]
        vs = [r["metrics"]["vs_lmi"] for r in res.results.values() if r["params"]["n_cars"] == n]
        assert float(row["total"]) == pytest.approx(np.mean(totals), rel=1e-12)
        assert float(row["total_std"]) == pytest.approx(np.std(totals, ddof=1), rel=1e-12)
        assert float(row["vs_lmi"]) == pytest.approx(np.mean(vs), rel=1e-12)
        assert row["n_seeds"] == "2" and row["n_failed"] == "0"
    md = (out / "results.md").read_text()
    assert f"{float(table[4]['total']):.1f} ± {float(table[4]['total_std']):.1f}" in md
    assert "## Failures\n\nNone." in md
    assert (out / "plots" / "n_cars.png").stat().st_size > 0
    # the LMI switcher on the same held-out episodes does not depend on the training seed
    lmi = {r["params"]["n_cars"]: set() for r in res.results.values()}
    for r in res.results.values():
        lmi[r["params"]["n_cars"]].add(r["metrics"]["baselines"]["lmi"])
    assert all(len(v) == 1 for v in lmi.values())


# ------------------------------------------------------------------ failures and resume


def fake_metrics(t):
    """Metrics that depend on the trial (so that the table can be checked), without training."""
    total = 1000.0 + 10.0 * t.params["n_cars"] + t.seed
    return {
        "metrics": {
            "total": total,
            "vs_lmi": total / 1000.0 - 1.0,
            "J_x": total - 1.0,
            "J_e": 1.0,
            "comm": 0.0,
            "links_mean": 0.0,
            "switches": 0.0,
            "baselines": {"lmi": 1000.0},
        },
        "timings": {"train_s": 0.0},
    }


def make_hook(marks: Path, always_fail_seed: int | None, flaky_seed: int | None):
    """A trial function that logs every call, always fails one seed, and fails another seed once."""

    def hook(trial, folder):
        with open(marks / "calls.log", "a") as fh:
            fh.write(trial.id + "\n")
        print(f"hook ran {trial.id}")
        if trial.seed == always_fail_seed:
            raise RuntimeError(f"boom for seed {trial.seed}")
        if trial.seed == flaky_seed and not (marks / f"{trial.id}.once").exists():
            (marks / f"{trial.id}.once").write_text("failed once")
            raise ValueError("flaky first attempt")
        return fake_metrics(trial)

    return hook


def calls(marks: Path) -> list[str]:
    p = marks / "calls.log"
    return p.read_text().split() if p.exists() else []


def test_a_failed_trial_is_retried_once_then_reported(tmp_path, local_ray):
    marks = tmp_path / "marks"
    marks.mkdir()
    out = tmp_path / "sw"
    s = spec(seed=[0, 1, 2], n_cars=[2])
    res = sw.run_sweep(s, out, trial_fn=make_hook(marks, always_fail_seed=1, flaky_seed=2))
    by_seed = {r["params"]["seed"]: r for r in res.results.values()}
    assert by_seed[0]["status"] == "finished" and by_seed[0]["attempts"] == 1
    bad, flaky = by_seed[1], by_seed[2]
    assert bad["status"] == "failed" and bad["attempts"] == 2
    assert bad["error"] == "RuntimeError: boom for seed 1"
    assert [e["attempt"] for e in bad["errors"]] == [1, 2]
    assert "Traceback" in bad["errors"][1]["traceback"]
    assert flaky["status"] == "finished" and flaky["attempts"] == 2
    assert flaky["errors"][0]["error"] == "ValueError: flaky first attempt"
    assert res.failed == [bad["id"]]
    assert sorted(calls(marks)) == sorted([by_seed[0]["id"]] + [bad["id"]] * 2 + [flaky["id"]] * 2)
    # the failed trial keeps its folder and log; its result file says why
    log = (out / "trials" / bad["id"] / "log.txt").read_text()
    assert "boom for seed 1" in log and f"hook ran {bad['id']}" in log
    on_disk = json.loads((out / "trials" / bad["id"] / "result.json").read_text())
    assert on_disk["status"] == "failed" and on_disk["attempts"] == 2
    # reported in the table (the group's mean is over the seeds that finished) and in the failures
    md = (out / "results.md").read_text()
    assert f"- `{bad['id']}` (failed after 2 attempts): RuntimeError: boom for seed 1" in md
    assert "| 2 | 2/3 (1 failed) | 1021.0 ± 1.4 |" in md  # seeds 0 and 2: 1020 and 1022
    with open(out / "trials.csv") as fh:
        rows = {r["id"]: r for r in csv.DictReader(fh)}
    assert rows[bad["id"]]["status"] == "failed" and "boom" in rows[bad["id"]]["error"]
    assert len(rows) == 3


def test_resume_skips_finished_trials(tmp_path, local_ray):
    marks = tmp_path / "marks"
    marks.mkdir()
    out = tmp_path / "sw"
    s = spec(seed=[0, 1], n_cars=[2, 3])
    first = sw.run_sweep(s, out, trial_fn=make_hook(marks, always_fail_seed=1, flaky_seed=None))
    assert len(first.failed) == 2 and len(calls(marks)) == 2 + 2 * 2
    finished = [i for i, r in first.results.items() if r["status"] == "finished"]
    mtimes = {i: (out / "trials" / i / "result.json").stat().st_mtime_ns for i in finished}
    # without --resume the folder is not overwritten
    with pytest.raises(FileExistsError, match="continue it with --resume"):
        sw.run_sweep(s, out, trial_fn=make_hook(marks, None, None))
    # an interrupted trial: its folder is there but it has no result
    lost = finished[0]
    (out / "trials" / lost / "result.json").unlink()
    (marks / "calls.log").unlink()
    again = sw.run_sweep(s, out, resume=True, trial_fn=make_hook(marks, always_fail_seed=None, flaky_seed=None))
    assert sorted(again.ran) == sorted(first.failed + [lost])
    assert sorted(calls(marks)) == sorted(first.failed + [lost])  # the other finished trial did not run
    assert not again.failed
    kept = finished[1]
    assert (out / "trials" / kept / "result.json").stat().st_mtime_ns == mtimes[kept]
    with open(out / "results.csv") as fh:
        table = {int(r["n_cars"]): float(r["total"]) for r in csv.DictReader(fh)}
    assert table == {2: 1020.5, 3: 1030.5}
    # a third resume has nothing to run and starts no Ray
    (marks / "calls.log").unlink()
    third = sw.run_sweep(s, out, resume=True, trial_fn=make_hook(marks, None, None))
    assert third.ran == [] and calls(marks) == []


# ------------------------------------------------------------------ cluster addresses


def test_unreachable_address_is_a_clear_error_within_30_s(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free once closed: nothing listens there
    p = tmp_path / "tiny.yml"
    p.write_text(yaml.safe_dump(spec(seed=[0])))
    env = {**os.environ, "COALENV_CACHE_DIR": str(tmp_path / "cache")}
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "agents.cli", "sweep", "--spec", str(p), "--out", str(tmp_path / "o")]
    proc = subprocess.run(
        [*cmd, "--address", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env
    )
    elapsed = time.perf_counter() - t0
    assert proc.returncode == 2, proc.stderr
    assert f"--address 127.0.0.1:{port}: no Ray cluster answers there" in proc.stderr
    assert elapsed < 30
    assert not (tmp_path / "o").exists()  # nothing written before Ray is reached
    with pytest.raises(sw.SweepError, match="expected HOST:PORT"):
        sw.check_address("not an address")


def test_the_specs_in_the_readme_and_benchmarks_are_valid():
    text = (ROOT / "README.md").read_text()
    block = text.split("## Sweeps (Ray)")[1].split("```yaml\n")[1].split("```")[0]
    readme = sw.load_sweep(yaml.safe_load(block), "README")
    assert len(readme.trials) == 3 * 3 * 3 * 2 * 2 * 20
    tiny = sw.load_sweep(ROOT / "benchmarks" / "sweeps" / "tiny.yml")
    assert len(tiny.trials) == 8 and tiny.swept == ["algo", "seed", "n_cars"]
