"""Faults of runs and outputs: kill -9 and resume, damaged checkpoints, DQN replay buffers, two runs
into one folder, outputs that cannot be written, and writes interrupted half-way.

Each fault ends in a clear error (its class, and a message naming the file or folder) or in a
correct result (the step accounting, the files that survive), checked against numbers that an
independent count gives: PPO trains ``n_epochs`` updates per rollout, so a model's ``_n_updates``
says how many rollouts its weights were trained on, and a DQN replay buffer's ``pos`` says how
many steps it holds.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")

from agents.cli import main  # noqa: E402
from agents.train import checkpoints, latest_checkpoint, replay_buffer_path, train  # noqa: E402
from coalenv import atomic  # noqa: E402
from coalenv.errors import CheckpointError, NoCheckpointError, RunFolderError  # noqa: E402
from coalenv.runfolder import LOCK_NAME, claim_folder  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = "coalenv/Platoon-v0"
#: PPO rollouts of 64 steps x 2 envs = 128 env steps, each trained for N_EPOCHS updates.
N_EPOCHS = 2
ROLLOUT = 128
PPO_HP = {ENV: {"n_steps": 64, "batch_size": 128, "n_epochs": N_EPOCHS, "policy_kwargs": {"net_arch": [16, 16]}}}
#: DQN with a small buffer (the shipped one holds 100k steps) and no gradient step before 2000.
DQN_HP = {ENV: {"buffer_size": 1000, "policy_kwargs": {"net_arch": [16, 16]}}}
NO_EVAL = 10**8


def hp_file(tmp_path: Path, hp: dict) -> Path:
    p = tmp_path / "hp.yml"
    p.write_text(yaml.safe_dump(hp))
    return p


def cli_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def train_cmd(out: Path, hp: Path, timesteps: int, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "agents.cli", "train", "--algo", "ppo", "--timesteps", str(timesteps)]
    cmd += ["--n-envs", "2", "--hyperparams", str(hp), "--out", str(out), "--no-progress"]
    return cmd + ["--eval-freq", str(NO_EVAL), *extra]


def ppo_rollouts_trained(path: Path) -> tuple[int, int]:
    """``(num_timesteps, steps its weights were trained on)`` of a saved PPO model."""
    from stable_baselines3 import PPO

    m = PPO.load(path, device="cpu")
    return m.num_timesteps, m._n_updates // N_EPOCHS * ROLLOUT


def buffer_steps(path: Path) -> int:
    """The env steps a saved DQN replay buffer holds."""
    from stable_baselines3.common.save_util import load_from_pkl

    buf = load_from_pkl(path)
    assert not buf.full
    return buf.pos * buf.n_envs


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


# ------------------------------------------------------------------ checkpoint / resume accounting


def test_kill_9_then_resume_trains_exactly_the_remaining_steps(tmp_path, capsys):
    out, hp, total = tmp_path / "run", hp_file(tmp_path, PPO_HP), 6144
    proc = subprocess.Popen(
        train_cmd(out, hp, total, "--checkpoint-freq", "256"),
        cwd=ROOT,
        env=cli_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 150
    while latest_checkpoint(out) is None and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, err
    assert not (out / "model.zip").exists()  # killed mid-run
    # every checkpoint left behind holds exactly the steps its weights were trained on
    saved = checkpoints(out)
    assert saved
    for c in saved:
        steps, trained = ppo_rollouts_trained(c)
        assert steps == trained == int(c.name.split("_")[1]) and steps % 256 == 0
    start = saved[0]
    done = int(start.name.split("_")[1])
    assert 0 < done < total
    assert (out / LOCK_NAME).read_text().startswith(f"pid {proc.pid} ")  # the lock of the killed run
    summary = tmp_path / "summary.json"
    argv = train_cmd(out, hp, total, "--checkpoint-freq", "256", "--resume", "--json", str(summary))[3:]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"taking over the folder from a run that ended without releasing it (pid {proc.pid} " in printed
    assert f"resuming {start.name} at {done} steps; training {total - done} more to {total}" in printed
    steps, trained = ppo_rollouts_trained(out / "model.zip")
    assert steps == trained == total  # nothing counted twice, nothing counted untrained
    acc = json.loads((out / "train.json").read_text())
    assert acc["resumed_from"] == f"checkpoints/{start.name}"
    assert (acc["steps_from_checkpoint"], acc["steps_trained"], acc["num_timesteps"]) == (done, total - done, total)
    assert json.loads(summary.read_text())["steps"] == acc
    assert not (out / LOCK_NAME).exists()  # released


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_last_good_one(tmp_path, capsys, damage):
    out, hp = tmp_path / "run", hp_file(tmp_path, PPO_HP)
    kw = dict(n_envs=2, hyperparams=hp, progress=False, eval_freq=NO_EVAL, checkpoint_freq=ROLLOUT)
    train("ppo", ENV, 4 * ROLLOUT, 0, out, **kw)
    names = [c.name for c in checkpoints(out)]
    assert names == [f"model_{k * ROLLOUT}_steps.zip" for k in (4, 3, 2, 1)]
    newest = out / "checkpoints" / names[0]
    data = newest.read_bytes()
    newest.write_bytes(
        {
            "truncated": data[: len(data) // 2],
            "empty": b"",
            "garbage": data[:100] + bytes(len(data) - 200) + data[-100:],
        }[damage]
    )
    capsys.readouterr()
    train("ppo", ENV, 6 * ROLLOUT, 0, out, resume=True, **kw)
    printed = capsys.readouterr().out
    assert f"--resume: skipping {newest}" in printed
    assert f"resuming {names[1]} (the newest that loads) at {3 * ROLLOUT} steps; training {3 * ROLLOUT} more" in printed
    assert ppo_rollouts_trained(out / "model.zip") == (6 * ROLLOUT, 6 * ROLLOUT)
    acc = json.loads((out / "train.json").read_text())
    assert [s["file"] for s in acc["skipped_checkpoints"]] == [f"checkpoints/{names[0]}"]
    assert acc["steps_from_checkpoint"] == 3 * ROLLOUT and acc["steps_trained"] == 3 * ROLLOUT
    if damage == "garbage":  # no checkpoint loads: an error that names each one
        for c in checkpoints(out):
            c.write_bytes(c.read_bytes()[:50])
        with pytest.raises(NoCheckpointError, match="no checkpoint in .* loads") as exc:
            train("ppo", ENV, 8 * ROLLOUT, 0, out, resume=True, **kw)
        for c in checkpoints(out):
            assert c.name in str(exc.value)
        assert isinstance(exc.value, FileNotFoundError) and "\n" not in str(exc.value)


def test_dqn_resumes_with_its_replay_buffer_or_says_it_is_empty(tmp_path, capsys):
    out, hp = tmp_path / "run", hp_file(tmp_path, DQN_HP)
    base = ["train", "--algo", "dqn", "--n-envs", "2", "--hyperparams", str(hp), "--out", str(out)]
    base += ["--no-progress", "--eval-freq", str(NO_EVAL), "--checkpoint-freq", "160"]
    assert main([*base, "--timesteps", "320"]) == 0
    # DQN rollouts are train_freq 4 x 2 envs = 8 steps; 160 is a rollout start. Each buffer holds
    # the steps its checkpoint counts (a checkpoint inside a step would miss that step's transition)
    ckpts = checkpoints(out)
    assert [c.name for c in ckpts] == ["model_320_steps.zip", "model_160_steps.zip"]
    assert [buffer_steps(replay_buffer_path(c)) for c in ckpts] == [320, 160]
    assert main([*base, "--timesteps", "400", "--resume"]) == 0
    assert buffer_steps(replay_buffer_path(latest_checkpoint(out))) == 400  # continued, not restarted
    missing = replay_buffer_path(latest_checkpoint(out))
    missing.unlink()
    capsys.readouterr()
    assert main([*base, "--timesteps", "480", "--resume"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"{latest_checkpoint(out)}: its replay buffer {missing.name} is missing" in line
    assert "--empty-buffer" in line
    assert json.loads((out / "train.json").read_text())["num_timesteps"] == 400  # nothing was trained
    with pytest.raises(CheckpointError, match="replay buffer"):
        train("dqn", ENV, 480, 0, out, n_envs=2, hyperparams=hp, resume=True, progress=False, eval_freq=NO_EVAL)
    assert main([*base, "--timesteps", "480", "--resume", "--empty-buffer"]) == 0
    assert "resuming with an empty one (--empty-buffer)" in capsys.readouterr().out
    acc = json.loads((out / "train.json").read_text())
    assert acc["empty_replay_buffer"] is True and acc["steps_from_checkpoint"] == 400 and acc["num_timesteps"] == 480
    assert buffer_steps(replay_buffer_path(latest_checkpoint(out))) == 80  # only the steps after the resume


def test_sigint_of_dqn_saves_a_buffer_that_holds_the_counted_steps(tmp_path):
    out, hp = tmp_path / "run", hp_file(tmp_path, {ENV: {**DQN_HP[ENV], "buffer_size": 20_000}})
    cmd = [sys.executable, "-m", "agents.cli", "train", "--algo", "dqn", "--timesteps", "10000000"]
    cmd += ["--n-envs", "2", "--hyperparams", str(hp), "--out", str(out), "--no-progress"]
    cmd += ["--eval-freq", str(NO_EVAL), "--checkpoint-freq", "400"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 150
    while latest_checkpoint(out) is None and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    ckpt = latest_checkpoint(out)
    steps = int(ckpt.name.split("_")[1])
    assert f"interrupted at {steps} trained steps" in stdout
    assert steps % 2 == 0 and buffer_steps(replay_buffer_path(ckpt)) == steps


# ------------------------------------------------------------------ concurrent runs


def test_two_trains_into_one_folder_one_succeeds_the_other_fails_at_once(tmp_path):
    out, hp = tmp_path / "run", hp_file(tmp_path, PPO_HP)
    procs = [
        subprocess.Popen(
            train_cmd(out, hp, 8192, "--seed", str(seed), "--checkpoint-freq", "100000"),
            cwd=ROOT,
            env=cli_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in (0, 1)
    ]
    ended = {}
    while len(ended) < 2:
        for i, p in enumerate(procs):
            if i not in ended and p.poll() is not None:
                ended[i] = (time.time(), *p.communicate())
        time.sleep(0.05)
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [e[2] for e in ended.values()]
    win = next(i for i, p in enumerate(procs) if p.returncode == 0)
    lose = 1 - win
    line = one_error_line(ended[lose][2])
    assert line.startswith(f"coalenv train: error: --out {out}: in use by another run (pid {procs[win].pid} ")
    assert ended[lose][0] < ended[win][0]  # it failed while the other was still training
    # the folder holds one run: its arguments, its one command line, its model
    assert yaml.safe_load((out / "args.yml").read_text())["seed"] == win
    (cmd,) = (out / "command.txt").read_text().splitlines()
    assert f"--seed {win}" in cmd
    assert ppo_rollouts_trained(out / "model.zip") == (8192, 8192)
    assert not (out / LOCK_NAME).exists()


def test_a_held_folder_is_refused_by_name_and_a_stale_lock_is_taken_over(tmp_path):
    out = tmp_path / "run"
    with claim_folder(out) as held:
        assert held.held and (out / LOCK_NAME).read_text().startswith(f"pid {os.getpid()} ")
        with pytest.raises(RunFolderError, match=rf"--out {out}: in use by another run \(pid {os.getpid()} "):
            claim_folder(out)
        with pytest.raises(RunFolderError, match="in use by another run"):
            train("ppo", ENV, 128, 0, out, progress=False)
    assert not (out / LOCK_NAME).exists()
    (out / LOCK_NAME).write_text("pid 4242424 on elsewhere\n")  # left by a run that was killed
    said = []
    with claim_folder(out, log=said.append) as again:
        assert again.previous == "pid 4242424 on elsewhere"
    assert said == [
        f"{out}: taking over the folder from a run that ended without releasing it (pid 4242424 on elsewhere)"
    ]
    # a run of this host that was killed while writing: its unfinished temporaries go, no others
    (out / "sub").mkdir()
    mine = [out / ".a.json.4242424-0123abcd.tmp", out / "sub" / ".m.zip.4242424-89abcdef.tmp"]
    others = [out / ".b.json.4242425-0123abcd.tmp", out / "a.json.4242424-0123abcd.tmp"]
    for f in mine + others:
        f.write_text("half")
    (out / LOCK_NAME).write_text(f"pid 4242424 on {socket.gethostname()}\n")
    said.clear()
    with claim_folder(out, log=said.append):
        pass
    assert said[0].endswith("; removed 2 unfinished temporary file(s) it left")
    assert [f.exists() for f in mine + others] == [False, False, True, True]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RunFolderError, match=rf"--out {blocker / 'run'}: cannot create the folder"):
        claim_folder(blocker / "run")


def test_a_sweep_into_a_held_or_impossible_folder_fails_before_ray(tmp_path):
    ray = pytest.importorskip("ray")
    from agents import sweep as sw

    spec = {
        "name": "t",
        "trial": {"algo": "ppo", "timesteps": 128, "n_envs": 2, "eval_episodes": 2, "policies": ["lmi"]},
        "grid": {"seed": [0]},
    }
    out = tmp_path / "sw"
    with claim_folder(out, "--out"):
        with pytest.raises(RunFolderError, match=rf"--out {out}: in use by another run"):
            sw.run_sweep(spec, out)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RunFolderError, match=rf"--out {blocker / 'sw'}: .* {blocker} is not a folder"):
        sw.run_sweep(spec, blocker / "sw")
    assert not ray.is_initialized()


# ------------------------------------------------------------------ outputs


def test_a_path_whose_extension_contradicts_its_content_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    import agents.evaluate
    import agents.train
    import coalenv.experiment
    import coalenv.gains

    def never(*a, **k):
        raise AssertionError("the work started before the outputs were checked")

    for mod, name in (
        (agents.evaluate, "evaluate"),
        (agents.train, "train"),
        (coalenv.experiment, "reproduce"),
        (coalenv.gains, "design_table"),
    ):
        monkeypatch.setattr(mod, name, never)
    o = tmp_path / "o"
    o.mkdir()
    train = ["train", "--algo", "ppo", "--timesteps", "64", "--out", str(o / "r")]
    cases = [
        (["evaluate", "--policies", "lmi", "--json", str(o / "e.md")], "--json", "e.md", ".json"),
        (["evaluate", "--json", str(o / "e")], "--json", "e", ".json"),
        (["reproduce", "--json", str(o / "r.csv")], "--json", "r.csv", ".json"),
        (["design", "--out", str(o / "t.json")], "--out", "t.json", ".npz"),
        (["design", "--json", str(o / "d.npz")], "--json", "d.npz", ".json"),
        ([*train, "--json", str(o / "s.md")], "--json", "s.md", ".json"),
    ]
    for argv, opt, name, suffix in cases:
        assert main(argv) == 2, argv
        line = one_error_line(capsys.readouterr().err)
        assert f"{opt} {o / name}: expected a {suffix} file name" in line, line
    (o / "d.json").mkdir()
    assert main(["evaluate", "--json", str(o / "d.json")]) == 2
    assert f"--json {o / 'd.json'}: is a folder" in one_error_line(capsys.readouterr().err)
    assert sorted(p.name for p in o.iterdir()) == ["d.json"]  # nothing was written
    from agents.evaluate import write_outputs

    with pytest.raises(RunFolderError, match=r"e\.md: expected a \.json file name"):
        write_outputs({"policies": {}}, tmp_path / "e.md", None)


def test_evaluate_writes_its_json_and_the_table_and_csv_beside_it(tmp_path):
    cfg = tmp_path / "run.yml"
    cfg.write_text(yaml.safe_dump({"env": {"horizon_s": 5.0}}))
    doc_path = tmp_path / "o" / "e.json"
    argv = ["evaluate", "--policies", "lmi,random", "--episodes", "2", "--config", str(cfg), "--json", str(doc_path)]
    assert main(argv) == 0
    doc = json.loads(doc_path.read_text())  # still the JSON: the table went to e.md
    assert list(doc["policies"]) == ["lmi", "random"]
    assert (tmp_path / "o" / "e.md").read_text().startswith("|")
    rows = (tmp_path / "o" / "e.csv").read_text().splitlines()
    assert rows[0].startswith("policy,episode,total") and len(rows) == 1 + 2 * 2
    assert float(rows[1].split(",")[2]) == doc["policies"]["lmi"]["per_episode"][0]["total"]
    assert not [p for p in (tmp_path / "o").iterdir() if p.name.startswith(".")]  # no temporary left


def test_outputs_that_cannot_be_written_fail_before_training(tmp_path, capsys, monkeypatch):
    import agents.train

    calls = []
    monkeypatch.setattr(agents.train, "train", lambda *a, **k: calls.append(a))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    targets = [blocker / "s.json"]  # under a regular file: can never be created, even by root
    if os.geteuid() != 0:  # root writes in a read-only folder anyway
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        targets.append(ro / "s.json")
    for target in targets:
        argv = ["train", "--algo", "ppo", "--timesteps", "64", "--out", str(tmp_path / "r"), "--json", str(target)]
        assert main(argv) == 2
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"coalenv train: error: --json {target}: "), line
        assert f"{blocker} is not a folder" in line if target.parent == blocker else "cannot write in" in line
    assert calls == [] and not (tmp_path / "r").exists()
    monkeypatch.undo()
    # the run folder itself: refused when it is claimed, before any env is made
    with pytest.raises(RunFolderError, match=rf"--out {blocker / 'r'}: cannot create the folder"):
        train("ppo", ENV, 64, 0, blocker / "r", progress=False)
    for argv in (
        ["evaluate", "--policies", "lmi", "--plots", str(blocker / "plots")],
        ["reproduce", "--plots", str(blocker / "plots")],
    ):
        assert main(argv) == 2
        assert f"--plots {blocker / 'plots'}: {blocker / 'plots'} cannot be created" in one_error_line(
            capsys.readouterr().err
        )


def test_an_interrupted_write_leaves_the_old_file_whole(tmp_path, monkeypatch, paper_table):
    p = tmp_path / "doc.json"
    atomic.write_json(p, {"v": 1})
    mode = p.stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask  # the permissions a plain open() gives

    def listing() -> list[str]:
        return sorted(q.name for q in tmp_path.iterdir())

    # the rename fails
    real_replace = os.replace
    monkeypatch.setattr(atomic.os, "replace", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left")))
    with pytest.raises(OSError, match="No space left"):
        atomic.write_json(p, {"v": 2})
    monkeypatch.setattr(atomic.os, "replace", real_replace)
    assert json.loads(p.read_text()) == {"v": 1} and listing() == ["doc.json"]
    # the writer fails half-way
    with pytest.raises(RuntimeError, match="half"), atomic.replacing(p, "w") as fh:
        fh.write('{"v": ')
        raise RuntimeError("half")
    assert json.loads(p.read_text()) == {"v": 1} and listing() == ["doc.json"]
    # the serializer fails before anything is written
    with pytest.raises(TypeError):
        atomic.write_json(tmp_path / "new.json", {"v": {1, 2}})
    assert listing() == ["doc.json"]
    # a gain table whose npz writer dies half-way
    t = paper_table.save(tmp_path / "t.npz")
    before = t.read_bytes()

    def half_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half an archive")
        raise MemoryError("killed half-way")

    monkeypatch.setattr(np, "savez", half_savez)
    with pytest.raises(MemoryError):
        paper_table.save(t)
    monkeypatch.undo()
    assert t.read_bytes() == before
    from coalenv.gains import GainTable

    assert GainTable.load(t, paper_table.config).fingerprint == paper_table.fingerprint
    # a figure whose renderer dies
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    png = atomic.save_figure(fig, tmp_path / "f.png")
    good = png.read_bytes()
    monkeypatch.setattr(fig, "savefig", lambda fh, **kw: (fh.write(b"\x89PNG"), 1 / 0))
    with pytest.raises(ZeroDivisionError):
        atomic.save_figure(fig, png)
    plt.close(fig)
    assert png.read_bytes() == good and listing() == ["doc.json", "f.png", "t.npz"]


def test_empty_buffer_without_resume_is_refused(tmp_path, capsys):
    """A flag that would do nothing is an error, not a silent no-op."""
    argv = ["train", "--algo", "dqn", "--timesteps", "64", "--out", str(tmp_path / "r"), "--empty-buffer"]
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--empty-buffer" in line and "--resume" in line, line
    assert not (tmp_path / "r").exists()
