import json

import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")

from agents.cli import main  # noqa: E402
from agents.common import RunConfig, heldout_initial_states, validation_initial_states  # noqa: E402
from agents.evaluate import evaluate, summarize  # noqa: E402
from agents.train import latest_checkpoint, load_hyperparams, train  # noqa: E402


@pytest.mark.parametrize(
    "algo,env_id",
    [
        ("ppo", "coalenv/Platoon-v0"),
        ("a2c", "coalenv/Platoon-v0"),
        ("dqn", "coalenv/Platoon-v0"),
        ("ppo", "coalenv/PlatoonShielded-v0"),
        ("ppo", "coalenv/PlatoonMA-v1"),
    ],
)
def test_smoke_training_writes_the_run_folder(tmp_path, algo, env_id):
    out = tmp_path / "run"
    path = train(algo, env_id, 512, 1, out, n_envs=2, progress=False, eval_freq=256, checkpoint_freq=256)
    assert path == out / "model.zip" and path.exists()
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (out / name).exists()
    args = yaml.safe_load((out / "args.yml").read_text())
    assert args["algo"] == algo and args["env"] == env_id and args["seed"] == 1
    assert RunConfig.from_file(out / "config.yml").env_id == env_id
    assert latest_checkpoint(out) is not None
    assert any((out / "tb").rglob("events.out.tfevents.*"))
    doc = evaluate([str(out)], RunConfig(), episodes=2, seed=3)
    (entry,) = doc["policies"].values()
    assert np.isfinite(entry["total"]["mean"])


def test_resume_continues_the_step_counter(tmp_path):
    from stable_baselines3 import PPO

    out = tmp_path / "run"
    train("ppo", "coalenv/Platoon-v0", 1024, 0, out, n_envs=2, progress=False, checkpoint_freq=512)
    first = PPO.load(out / "model.zip").num_timesteps
    assert first == 1024
    train("ppo", "coalenv/Platoon-v0", 2048, 0, out, n_envs=2, progress=False, checkpoint_freq=512, resume=True)
    again = PPO.load(out / "model.zip")
    assert again.num_timesteps == 2048  # continued from 1024, not restarted
    assert "1024 this run" in (out / "train_time.txt").read_text()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train("ppo", "coalenv/Platoon-v0", 10, 0, tmp_path / "empty", resume=True, progress=False)


def test_evaluation_is_deterministic_and_lmi_matches_reproduce(paper_table):
    from coalenv.experiment import paper_initial_condition, reproduce

    run = RunConfig()
    a = evaluate(["lmi", "random", "decentralized"], run, episodes=4, seed=5)
    b = evaluate(["lmi", "random", "decentralized"], run, episodes=4, seed=5)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    ref = reproduce(paper_table)["coalitional"]
    doc = evaluate(["lmi"], run, states=[paper_initial_condition()])
    ep = doc["policies"]["lmi"]["per_episode"][0]
    assert ep["topologies"] == ref.topologies
    assert ep["J_x"] == pytest.approx(ref.J_x, rel=1e-12)
    assert ep["total"] == pytest.approx(ref.J_x + ref.J_e + ref.comm, rel=1e-12)


def test_heldout_and_validation_sets_are_fixed_and_disjoint():
    run = RunConfig()
    h1 = heldout_initial_states(run, 5, 0)
    h2 = heldout_initial_states(run, 5, 0)
    v = validation_initial_states(run)
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(h1, h2))
    assert not any(np.array_equal(a[0], b[0]) for a in h1 for b in v)
    assert not np.array_equal(heldout_initial_states(run, 1, 1)[0][0], h1[0][0])


def test_paired_statistics_are_exact():
    from scipy import stats

    x = [1.0, 2.0, 4.0, 7.0]
    s = summarize(x)
    half = stats.t.ppf(0.975, 3) * np.std(x, ddof=1) / 2.0
    assert s["mean"] == 3.5 and s["ci95"] == pytest.approx([3.5 - half, 3.5 + half])
    doc = evaluate(["lmi", "centralized"], RunConfig(), episodes=3, seed=0)
    pol = doc["policies"]
    d = [c["total"] - b["total"] for c, b in zip(pol["centralized"]["per_episode"], pol["lmi"]["per_episode"])]
    assert pol["centralized"]["vs_lmi"]["mean"] == pytest.approx(np.mean(d))
    assert pol["lmi"]["vs_lmi"]["mean"] == 0.0


def test_bad_names_suggest_the_nearest(tmp_path, capsys):
    assert main(["train", "--algo", "ppp", "--timesteps", "10", "--out", str(tmp_path)]) == 2
    assert "did you mean 'ppo'" in capsys.readouterr().err
    assert (
        main(["train", "--algo", "ppo", "--env", "coalenv/Platon-v0", "--timesteps", "10", "--out", str(tmp_path)]) == 2
    )
    assert "did you mean 'coalenv/Platoon-v0'" in capsys.readouterr().err
    assert main(["evaluate", "--policies", "lmii", "--episodes", "1"]) == 2
    assert "did you mean 'lmi'" in capsys.readouterr().err


def test_unknown_hyperparameters_are_listed(tmp_path):
    hp = tmp_path / "hp.yml"
    hp.write_text(yaml.safe_dump({"coalenv/Platoon-v0": {"n_steps": 64, "learnin_rate": 1e-3, "foo": 1}}))
    with pytest.raises(ValueError, match=r"unknown hyperparameter\(s\) \['foo', 'learnin_rate'\]"):
        load_hyperparams("ppo", "coalenv/Platoon-v0", hp)


def test_model_for_another_layout_is_a_clear_error(tmp_path):
    out = tmp_path / "run"
    cfg = tmp_path / "priv.yml"
    cfg.write_text(yaml.safe_dump({"env": {"observe": "true"}}))
    train("ppo", "coalenv/Platoon-v0", 256, 0, out, n_envs=1, config=cfg, progress=False)
    with pytest.raises(ValueError, match="made for another env or observation layout"):
        evaluate([str(out)], RunConfig(), episodes=1)


def test_sigint_saves_a_checkpoint(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    code = (
        "from agents.cli import main; import sys; "
        f"sys.exit(main(['train', '--algo', 'ppo', '--timesteps', '10000000', '--out', r'{out}', "
        "'--no-progress', '--n-envs', '2', '--checkpoint-freq', '100000000']))"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "args.yml").exists() and time.time() < deadline:  # training has started
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130
    ckpt = latest_checkpoint(out)
    assert ckpt is not None and "interrupted at" in stdout
    steps = int(ckpt.stem.split("_")[1])
    # only trained steps are counted: a whole number of PPO rollouts (n_steps 256 x 2 envs)
    assert steps > 0 and steps % 512 == 0


def test_multi_agent_adapter_is_seeded():
    import coalenv
    from agents.multiagent import ParallelEnvVecEnv

    obs = []
    for _ in range(2):
        v = ParallelEnvVecEnv(lambda: coalenv.parallel_env(), 2)
        v.seed(123)
        obs.append(v.reset())
    np.testing.assert_array_equal(obs[0], obs[1])
    assert obs[0].shape == (8, 33) and not np.array_equal(obs[0][:4], obs[0][4:])


def test_disturbed_evaluation_is_repeatable_and_paired():
    run = RunConfig.from_mapping({"env": {"leader": "random", "process_noise": 0.01}})
    a = evaluate(["lmi", "centralized"], run, episodes=2, seed=1)
    b = evaluate(["lmi", "centralized"], run, episodes=2, seed=1)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    one = evaluate(["lmi"], RunConfig(), episodes=1)
    assert one["policies"]["lmi"]["total"]["ci95"] is None
    json.loads(json.dumps(one, allow_nan=False))


def test_resume_with_other_arguments_is_refused(tmp_path):
    from agents.train import replay_buffer_path

    out = tmp_path / "run"
    train("dqn", "coalenv/Platoon-v0", 600, 0, out, n_envs=2, progress=False, checkpoint_freq=300)
    sb3_buffers = sorted((out / "checkpoints").glob("model_replay_buffer_*_steps.pkl"))
    # checkpoints are taken at rollout starts: DQN's rollouts are train_freq 4 x 2 envs = 8 steps,
    # so the first one at or past 300 steps is at 304
    assert sb3_buffers and replay_buffer_path(out / "checkpoints" / "model_304_steps.zip") == sb3_buffers[0]
    with pytest.raises(ValueError, match=r"trained with other \['seed'\]"):
        train("dqn", "coalenv/Platoon-v0", 1200, 5, out, n_envs=2, progress=False, resume=True)
    train("dqn", "coalenv/Platoon-v0", 1200, 0, out, n_envs=2, progress=False, resume=True)
    assert len((out / "command.txt").read_text().splitlines()) == 2


def test_deeper_oracle_is_no_worse_on_the_paper_run():
    from coalenv.experiment import paper_initial_condition

    doc = evaluate(["oracle", "oracle:2", "lmi"], RunConfig(), states=[paper_initial_condition()])
    pol = doc["policies"]
    assert pol["oracle"]["total"]["mean"] < pol["lmi"]["total"]["mean"]
    assert pol["oracle:2"]["total"]["mean"] <= pol["oracle"]["total"]["mean"] * (1 + 1e-12)


def test_run_folders_are_not_overwritten_and_best_models_evaluate(tmp_path):
    out = tmp_path / "run"
    train("a2c", "coalenv/Platoon-v0", 400, 0, out, n_envs=2, progress=False, eval_freq=200)
    with pytest.raises(FileExistsError, match="holds a run already"):
        train("a2c", "coalenv/Platoon-v0", 400, 0, out, n_envs=2, progress=False)
    doc = evaluate([str(out / "best" / "best_model.zip")], RunConfig(), episodes=2)
    assert list(doc["policies"]) == ["a2c:run/best_model"]
    assert doc["config"]["env_id"] == "coalenv/Platoon-v0" and doc["config"]["platoon"]["n_cars"] == 4
    with pytest.raises(FileNotFoundError, match="no model there"):
        evaluate([str(tmp_path / "missing.zip")], RunConfig(), episodes=1)


def test_hyperparameter_files_update_the_shipped_values(tmp_path):
    hp = tmp_path / "hp.yml"
    hp.write_text(yaml.safe_dump({"coalenv/Platoon-v0": {"learning_rate": 1e-3}}))
    merged = load_hyperparams("ppo", "coalenv/Platoon-v0", hp)
    shipped = load_hyperparams("ppo", "coalenv/Platoon-v0")
    assert merged["learning_rate"] == 1e-3 and merged["n_envs"] == shipped["n_envs"] == 8
    for reserved in ("seed", "_init_setup_model", "tensorboard_log"):
        hp.write_text(yaml.safe_dump({"coalenv/Platoon-v0": {reserved: 1}}))
        with pytest.raises(ValueError, match="unknown hyperparameter"):
            load_hyperparams("ppo", "coalenv/Platoon-v0", hp)
    hp.write_text("coalenv/Platoon-v0: [1,")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_hyperparams("ppo", "coalenv/Platoon-v0", hp)


def test_the_train_command_passes_train_its_own_parameters(tmp_path, monkeypatch):
    """Every option of `coalenv train` is one of train()'s parameters; an option not given keeps train()'s default."""
    import functools
    import inspect

    import agents.train

    real = agents.train.train
    calls = []

    @functools.wraps(real)
    def record(*args, **kwargs):
        calls.append(dict(inspect.signature(real).bind(*args, **kwargs).arguments))
        return tmp_path / "model.zip"

    monkeypatch.setattr(agents.train, "train", record)
    out = str(tmp_path / "r")
    base = ["train", "--algo", "ppo", "--timesteps", "64", "--out", out]
    assert main(base) == 0
    assert calls[-1] == {"algo": "ppo", "env_id": None, "timesteps": 64, "seed": 0, "out": out, "argv": None}
    every = ["--env", "coalenv/PlatoonShielded-v0", "--seed", "3", "--n-envs", "2", "--config", "c.yml"]
    every += ["--hyperparams", "h.yml", "--resume", "--eval-freq", "7", "--checkpoint-freq", "9"]
    every += ["--no-progress", "--empty-buffer", "--scenario", "hetero"]
    assert main(base + every) == 0
    assert calls[-1] == {
        "algo": "ppo",
        "env_id": "coalenv/PlatoonShielded-v0",
        "timesteps": 64,
        "seed": 3,
        "out": out,
        "n_envs": 2,
        "config": "c.yml",
        "hyperparams": "h.yml",
        "resume": True,
        "progress": False,
        "eval_freq": 7,
        "checkpoint_freq": 9,
        "argv": None,
        "empty_buffer": True,
        "scenario": "hetero",
    }
    assert set(calls[-1]) == set(inspect.signature(real).parameters)  # the command reaches every parameter
