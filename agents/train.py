"""`coalenv train`: Stable-Baselines3 switchers with checkpoints, resume and a fixed validation set."""

from __future__ import annotations

import re
import shlex
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import yaml

from coalenv.errors import ConfigError, MissingExtraError
from coalenv.validate import integer, load_yaml, mapping

from .common import ALGOS, HYPERPARAMS_DIR, FixedInitialStates, RunConfig, check_name, validation_initial_states
from .hyperparameters import MAX_ENVS, RESERVED, check_hyperparams  # noqa: F401  (RESERVED re-exported)

#: Training seeds stay below this, so that no training env stream is a test stream.
MAX_TRAIN_SEED = 2**31 - 1
CHECKPOINT_PREFIX = "model"


def algo_class(algo: str):
    check_name("algorithm", algo, ALGOS)
    try:
        import stable_baselines3 as sb3
    except ImportError:
        raise MissingExtraError(
            "training needs the RL extra: pip install torch==2.13.0 && pip install 'coalenv[rl]'"
        ) from None

    return {"ppo": sb3.PPO, "a2c": sb3.A2C, "dqn": sb3.DQN}[algo]


def _read_hyperparams(p: Path) -> dict[str, Any]:
    """A hyperparameter file: YAML (duplicate keys refused) mapping env ids to hyperparameters."""
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the file ({exc.strerror or exc})") from None
    data = load_yaml(text, str(p))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of env ids to hyperparameters")
    return data


def load_hyperparams(
    algo: str,
    env_id: str,
    path: str | Path | None = None,
    n_envs: int | None = None,
) -> dict[str, Any]:
    """The hyperparameters of ``algo`` for ``env_id``: the shipped yaml, updated by ``path``'s entry,
    checked against what SB3 accepts (`agents.hyperparameters`) before any training starts;
    ``n_envs`` is the command line's, when given."""
    check_name("algorithm", algo, ALGOS)
    shipped = HYPERPARAMS_DIR / f"{algo}.yml"
    hp = mapping(f"{shipped}: {env_id}", _read_hyperparams(shipped).get(env_id))
    src = str(shipped)
    if path:
        p = Path(path)
        data = _read_hyperparams(p)
        if env_id not in data:
            raise ConfigError(f"{p}: no hyperparameters for {env_id!r}; it has {sorted(data, key=str)}")
        hp.update(mapping(f"{p}: {env_id}", data[env_id]))  # the file's keys replace the shipped ones
        src = str(p)
    elif not hp:
        raise ConfigError(f"{shipped}: no hyperparameters for {env_id!r}")
    from .common import MULTI_AGENT_ID

    return check_hyperparams(algo, hp, src, n_envs=n_envs, multi_agent=env_id == MULTI_AGENT_ID)


def make_train_env(run: RunConfig, n_envs: int, seed: int):
    """SB3 VecEnv of ``n_envs`` envs (env i seeded ``seed + i``), with episode monitoring."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecMonitor

    if run.multi_agent:
        from .multiagent import ParallelEnvVecEnv

        venv = ParallelEnvVecEnv(run.make_parallel_env, n_envs)
        venv.seed(seed)
        return VecMonitor(venv)
    return make_vec_env(run.env_id, n_envs=n_envs, seed=seed, env_kwargs=run.env_kwargs())


def latest_checkpoint(out: Path) -> Path | None:
    best, best_steps = None, -1
    for p in (out / "checkpoints").glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        m = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", p.name)
        if m and int(m.group(1)) > best_steps:
            best, best_steps = p, int(m.group(1))
    return best


def save_checkpoint(model: Any, out: Path) -> Path:
    path = out / "checkpoints" / f"{CHECKPOINT_PREFIX}_{model.num_timesteps}_steps.zip"
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
        model.save_replay_buffer(path.with_name(path.stem + "_replay_buffer.pkl"))
    return path


def train(
    algo: str,
    env_id: str | None,
    timesteps: int,
    seed: int,
    out: str | Path,
    n_envs: int | None = None,
    config: str | Path | None = None,
    hyperparams: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    eval_freq: int = 20_000,
    checkpoint_freq: int = 20_000,
    argv: list[str] | None = None,
) -> Path:
    """Train, checkpoint and save; returns the path of the final model."""
    cls = algo_class(algo)
    run = RunConfig.from_file(config, env_id)
    if run.multi_agent and algo == "dqn":
        raise ConfigError("algorithm 'dqn' needs a Discrete action space; the multi-agent env is MultiBinary per car")
    timesteps = integer("timesteps", timesteps, 1)
    seed = integer("seed", seed, 0, MAX_TRAIN_SEED)
    eval_freq = integer("eval_freq", eval_freq, 1)
    checkpoint_freq = integer("checkpoint_freq", checkpoint_freq, 1)
    n_envs = None if n_envs is None else integer("n_envs", n_envs, 1, MAX_ENVS)
    hp = load_hyperparams(algo, run.env_id, hyperparams, n_envs=n_envs)
    n_envs = int(n_envs or hp.pop("n_envs", 1))
    hp.pop("n_envs", None)
    policy = hp.pop("policy", "MlpPolicy")
    out = Path(out)
    if not resume and ((out / "model.zip").exists() or latest_checkpoint(out) is not None):
        raise FileExistsError(f"{out}: holds a run already; continue it with --resume or choose another --out")
    start = latest_checkpoint(out) if resume else None
    if resume:
        if start is None:
            raise FileNotFoundError(f"--resume: no checkpoint in {out / 'checkpoints'}")
        _check_resume_matches(out, algo, run, seed, n_envs, hp, policy)
    out.mkdir(parents=True, exist_ok=True)
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    torch.set_num_threads(1)
    venv = None
    if start is not None:
        import zipfile

        with zipfile.ZipFile(start) as z:  # steps done, to derive a fresh env seed for the rest
            done_steps = int(re.search(rb'"num_timesteps": (\d+)', z.read("data")).group(1))
        venv = make_train_env(run, n_envs, (seed + done_steps) % (MAX_TRAIN_SEED + 1))
        model = cls.load(start, env=venv, device="cpu", tensorboard_log=str(out / "tb"))
        for buf in (start.with_name(start.stem + "_replay_buffer.pkl"), _sb3_buffer_name(start)):
            if buf.exists():
                model.load_replay_buffer(buf)
                break
        done = model.num_timesteps
        if done >= timesteps:
            print(f"{out}: already at {done} >= {timesteps} steps; nothing to train")
        else:
            print(f"resuming {start.name} at {done} steps")
    else:
        import copy

        venv = make_train_env(run, n_envs, seed)
        # SB3 adds objects (e.g. A2C's optimizer class) to policy_kwargs in place: pass a copy
        model = cls(
            policy, venv, seed=seed, device="cpu", tensorboard_log=str(out / "tb"), verbose=0, **copy.deepcopy(hp)
        )
        done = 0
        _write_run_files(out, algo, run, timesteps, seed, n_envs, hp, policy)
    _append_command(out, argv)
    slots = venv.num_envs  # the multi-agent adapter has one slot per car and copy
    eval_cb = _eval_callback(run, out, eval_freq, slots, resume=start is not None)
    ckpt_cb = CheckpointCallback(
        save_freq=max(1, checkpoint_freq // slots),
        save_path=str(out / "checkpoints"),
        name_prefix=CHECKPOINT_PREFIX,
        save_replay_buffer=algo == "dqn",
    )
    stop = _interrupt_callback()
    callbacks = CallbackList([c for c in (ckpt_cb, eval_cb, stop) if c is not None])
    remaining = max(0, timesteps - done)
    # Ctrl-C stops cleanly; a handler can only be set from the main thread (a Ray Tune trial runs
    # its function in another thread, and is stopped by Tune)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT)
    if main_thread:
        signal.signal(signal.SIGINT, stop.request)
    t0 = time.perf_counter()
    try:
        if remaining:
            model.learn(
                total_timesteps=remaining,
                callback=callbacks,
                reset_num_timesteps=start is None,
                progress_bar=progress,
                tb_log_name=f"{algo}",
            )
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    if stop.requested:
        if algo in ("ppo", "a2c"):
            # the unfinished rollout was never trained on: count only the steps that were
            model.num_timesteps = stop.rollout_start
        path = save_checkpoint(model, out)
        print(f"interrupted at {model.num_timesteps} trained steps; checkpoint {path} (continue with --resume)")
        venv.close()
        raise KeyboardInterrupt
    elapsed = time.perf_counter() - t0
    final = out / "model.zip"
    model.save(final)
    save_checkpoint(model, out)
    ran = model.num_timesteps - done
    (out / "train_time.txt").write_text(
        f"{model.num_timesteps} steps; {ran} this run in {elapsed:.1f} s ({ran / max(elapsed, 1e-9):.0f} env-steps/s)\n"
    )
    venv.close()
    return final


def _sb3_buffer_name(ckpt: Path) -> Path:
    """SB3's CheckpointCallback name of the replay buffer saved with ``ckpt``."""
    steps = re.search(r"_(\d+)_steps", ckpt.name).group(1)
    return ckpt.with_name(f"{CHECKPOINT_PREFIX}_replay_buffer_{steps}_steps.pkl")


def _eval_callback(run: RunConfig, out: Path, eval_freq: int, slots: int, resume: bool):
    """EvalCallback on the fixed validation set; on resume it keeps the earlier history."""
    if run.multi_agent:
        return None  # the validation set is scored by `coalenv evaluate`
    import numpy as np
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.monitor import Monitor

    eval_env = Monitor(FixedInitialStates(run.make_env(), validation_initial_states(run)))
    cb = EvalCallback(
        eval_env,
        n_eval_episodes=len(eval_env.env.states),
        eval_freq=max(1, eval_freq // slots),
        best_model_save_path=str(out / "best"),
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
    )
    hist = out / "eval" / "evaluations.npz"
    if resume and hist.exists():
        with np.load(hist) as z:
            cb.evaluations_timesteps = list(z["timesteps"])
            cb.evaluations_results = [list(r) for r in z["results"]]
            cb.evaluations_length = [list(r) for r in z["ep_lengths"]]
        if cb.evaluations_results:
            cb.best_mean_reward = float(max(np.mean(r) for r in cb.evaluations_results))
    return cb


def _interrupt_callback():
    """A callback that stops learning at the next env step after SIGINT (``request`` is the handler)
    and remembers where the current rollout began."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Stop(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.requested = False
            self.rollout_start = 0

        def request(self, signum, frame) -> None:
            self.requested = True

        def _on_rollout_start(self) -> None:
            self.rollout_start = self.model.num_timesteps

        def _on_step(self) -> bool:
            return not self.requested

    return Stop()


def _check_resume_matches(out: Path, algo: str, run: RunConfig, seed: int, n_envs: int, hp, policy) -> None:
    """--resume must continue the same run: algorithm, env, config, seed, envs and hyperparameters."""
    saved_args = yaml.safe_load((out / "args.yml").read_text())
    saved_cfg = yaml.safe_load((out / "config.yml").read_text())
    now = {"algo": algo, "env": run.env_id, "seed": seed, "n_envs": n_envs, "policy": policy, "hyperparams": hp}
    diff = [k for k, v in now.items() if saved_args.get(k) != v]
    if saved_cfg != yaml.safe_load(yaml.safe_dump(run.to_dict(), sort_keys=False)):
        diff.append("config")
    if diff:
        raise ConfigError(f"--resume: {out} was trained with other {diff}; resume with the same arguments")


def _append_command(out: Path, argv: list[str] | None) -> None:
    cmd = argv if argv is not None else sys.argv
    with open(out / "command.txt", "a") as fh:
        fh.write(shlex.join(cmd) + "\n")


def _write_run_files(out: Path, algo, run: RunConfig, timesteps, seed, n_envs, hp, policy) -> None:
    (out / "config.yml").write_text(yaml.safe_dump(run.to_dict(), sort_keys=False))
    args = {
        "algo": algo,
        "env": run.env_id,
        "timesteps": timesteps,
        "seed": seed,
        "n_envs": n_envs,
        "policy": policy,
        "hyperparams": hp,
    }
    (out / "args.yml").write_text(yaml.safe_dump(args, sort_keys=False))
