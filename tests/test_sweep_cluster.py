"""`coalenv sweep` on a real two-node Ray cluster started on this machine.

The trials spread over both nodes; each node works in its own temporary folder and the trial
folders come back complete to the driver (no shared file system is used); a node killed while
it runs a trial has that trial run again on the other node.
"""

import csv
import json
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
ray = pytest.importorskip("ray")

from ray.cluster_utils import Cluster  # noqa: E402

from agents import sweep as sw  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: The head notices a dead node within about 1.5 s (Ray's default is about 15 s).
FAST_HEALTH_CHECKS = {
    "health_check_period_ms": 500,
    "health_check_failure_threshold": 3,
    "health_check_initial_delay_ms": 0,
}


def spec(seeds):
    """The shipped tiny sweep, made tinier: PPO for 256 steps (one rollout), 2 held-out episodes."""
    s = sw.read_spec(ROOT / "benchmarks" / "sweeps" / "tiny.yml")
    s["trial"].update(algo="ppo", timesteps=256, eval_episodes=2, policies=["lmi"])
    return {**s, "name": "cl", "grid": {"seed": list(seeds)}}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head node and a second node with one CPU each, each with its own TMPDIR (its local disk)."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the trial hooks below
    root = tmp_path_factory.mktemp("nodes")
    tmp = {"head": root / "head", "second": root / "second"}
    for p in tmp.values():
        p.mkdir()
    head_args = {"num_cpus": 1, "include_dashboard": False, "_system_config": FAST_HEALTH_CHECKS}
    c = Cluster(initialize_head=True, head_node_args={**head_args, "env_vars": {"TMPDIR": str(tmp["head"])}})
    second = c.add_node(num_cpus=1, env_vars={"TMPDIR": str(tmp["second"])})
    ray.init(address=c.address, include_dashboard=False, log_to_driver=False)
    try:
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        yield SimpleNamespace(
            cluster=c, second=second, tmp=tmp, ids={"head": c.head_node.node_id, "second": second.node_id}
        )
    finally:
        ray.shutdown()
        c.shutdown()


def node_name(cl, node_id):
    return next(name for name, i in cl.ids.items() if i == node_id)


def where_it_ran(trial, folder):
    """The real trial, after noting the folder it works in."""
    (folder / "where.txt").write_text(str(folder))
    return sw.train_and_evaluate(trial, folder)


def test_trials_spread_over_both_nodes_and_come_back_whole(tmp_path, cluster):
    out = tmp_path / "sw"
    res = sw.run_sweep(spec(range(4)), out, trial_fn=where_it_ran, log=lambda s: None)
    assert not res.failed and sorted(res.ran) == sorted(res.results) and len(res.results) == 4
    ran_on = {tid: node_name(cluster, r["node"]) for tid, r in res.results.items()}
    assert sorted(set(ran_on.values())) == ["head", "second"]
    totals = []
    for tid, r in res.results.items():
        assert r["attempts"] == 1 and r["timings"][0]["node"] == r["node"]
        folder = out / "trials" / tid
        # the trial worked in a temporary folder on its own node's disk, which it removed
        worked_in = Path((folder / "where.txt").read_text())
        assert worked_in.parent.parent == cluster.tmp[ran_on[tid]] and not worked_in.exists()
        # and its whole folder is now with the driver
        for name in ("train/model.zip", "train/args.yml", "evaluate/eval.json", "commands.txt", "log.txt"):
            assert (folder / name).is_file(), (tid, name)
        doc = json.loads((folder / "evaluate/eval.json").read_text())
        assert r["metrics"]["total"] == doc["policies"]["ppo:train"]["total"]["mean"]
        on_disk = json.loads((folder / "result.json").read_text())
        assert on_disk["status"] == "finished" and on_disk["node"] == r["node"]
        totals.append(r["metrics"]["total"])
    assert not [p for p in cluster.tmp.values() for p in p.glob("coalenv-trial-*")]
    with open(out / "results.csv") as fh:
        (row,) = csv.DictReader(fh)
    assert row["n_seeds"] == "4" and float(row["total"]) == pytest.approx(np.mean(totals), rel=1e-12)


def test_a_node_killed_mid_sweep_has_its_trial_run_again(tmp_path, cluster):
    marks = tmp_path / "marks"
    marks.mkdir()
    victim = cluster.ids["second"]

    def hook(trial, folder):
        node = ray.get_runtime_context().get_node_id()
        (marks / f"{trial.id}.{node}").write_text("started")
        if node == victim:  # hold the trial here until the node is killed under it
            time.sleep(120)
            raise TimeoutError("the second node was not killed")
        return sw.train_and_evaluate(trial, folder)

    killed_at = []

    def kill_when_busy():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(marks.glob(f"*.{victim}")):
            time.sleep(0.1)
        killed_at.append(time.time())
        cluster.cluster.remove_node(cluster.second, allow_graceful=False)

    killer = threading.Thread(target=kill_when_busy, daemon=True)
    killer.start()
    res = sw.run_sweep(spec(range(3)), tmp_path / "sw", trial_fn=hook, log=lambda s: None)
    killer.join(timeout=10)
    assert killed_at and not res.failed and len(res.results) == 3
    killed = {p.name.split(".")[0] for p in marks.glob(f"*.{victim}")}
    assert len(killed) == 1  # one CPU: the second node held one trial when it died
    head = cluster.ids["head"]
    ray_errors = {c.__name__ for c in _subclasses(ray.exceptions.RayError)}
    for tid, r in res.results.items():
        assert r["status"] == "finished" and r["node"] == head
        if tid in killed:
            # attempt 1 died with the node (the driver got Ray's error), attempt 2 ran on the head
            assert r["attempts"] == 2 and [e["attempt"] for e in r["errors"]] == [1]
            assert r["errors"][0]["error"].split(":")[0] in ray_errors, r["errors"][0]["error"]
            assert [x["node"] for x in r["timings"]] == [None, head]
            assert r["timings"][1]["start"] > killed_at[0]
            assert (marks / f"{tid}.{head}").exists()
        else:
            assert r["attempts"] == 1 and r["errors"] == []
        assert (tmp_path / "sw" / "trials" / tid / "train" / "model.zip").is_file()
    on_disk = json.loads((tmp_path / "sw" / "trials" / next(iter(killed)) / "result.json").read_text())
    assert on_disk["attempts"] == 2 and on_disk["status"] == "finished"
    # the cluster's view of the killed node lags its death by Ray's health-check period: wait for it
    deadline = time.monotonic() + 90
    while any(n["NodeID"] != head for n in ray.nodes() if n["Alive"]) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert [n for n in ray.nodes() if n["Alive"]] and all(n["NodeID"] == head for n in ray.nodes() if n["Alive"])


def _subclasses(cls):
    out = {cls}
    for sub in cls.__subclasses__():
        out |= _subclasses(sub)
    return out
