"""`coalenv train`: Stable-Baselines3 switchers with checkpoints, resume and a fixed validation set."""

from __future__ import annotations

import shlex
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from coalenv.atomic import publish, save_model, write_json, write_text
from coalenv.errors import CheckpointError, ConfigError, MissingExtraError, NoCheckpointError, RunFolderError
from coalenv.runfolder import claim_folder
from coalenv.validate import integer, load_yaml, mapping

from .checkpoints import (
    checkpoint_steps,
    checkpoints,
    latest_checkpoint,
    replay_buffer_path,
    rollout_checkpoints,
    save_checkpoint,
)
from .common import ALGOS, HYPERPARAMS_DIR, FixedInitialStates, RunConfig, check_name, validation_initial_states
from .hyperparameters import MAX_ENVS, RESERVED, check_hyperparams  # noqa: F401  (RESERVED re-exported)

#: Training seeds stay below this, so that no training env stream is a test stream.
MAX_TRAIN_SEED = 2**31 - 1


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


def _check_fresh(out: Path, resume: bool) -> None:
    """Without ``resume``, ``out`` must hold no run (no model, no checkpoint)."""
    if not resume and ((out / "model.zip").exists() or latest_checkpoint(out) is not None):
        raise RunFolderError(f"{out}: holds a run already; continue it with --resume or choose another --out")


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
    empty_buffer: bool = False,
    scenario: str | None = None,
) -> Path:
    """Train, checkpoint and save; returns the path of the final model.

    ``out`` is held by this run while it trains (`coalenv.runfolder.claim_folder`): a second run
    into it fails at once. ``resume`` continues from the newest checkpoint that loads and trains
    the remaining steps; an off-policy (DQN) checkpoint resumes with its replay buffer, or with an
    empty one only when ``empty_buffer`` is set. ``out/train.json`` records the step accounting.
    ``scenario`` (a `coalenv.scenarios` name) gives the platoon and env options that ``config``
    updates; a scenario's id as ``env_id`` does too. ``out/config.yml`` records it.
    """
    cls = algo_class(algo)
    run = RunConfig.from_file(config, env_id, scenario)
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
    if empty_buffer and not resume:
        raise ConfigError("--empty-buffer: only with --resume (a fresh run starts with an empty buffer anyway)")
    if resume and latest_checkpoint(out) is None:
        raise NoCheckpointError(f"--resume: no checkpoint in {out / 'checkpoints'}")
    _check_fresh(out, resume)
    with claim_folder(out, "--out"):
        _check_fresh(out, resume)  # again once held: a run that held the folder until now may have finished
        if resume:
            _check_resume_matches(out, algo, run, seed, n_envs, hp, policy)
        spec = _RunSpec(cls, algo, run, timesteps, seed, n_envs, hp, policy, out)
        return _train_held(spec, resume, progress, eval_freq, checkpoint_freq, argv, empty_buffer)


@dataclass(frozen=True)
class _RunSpec:
    cls: Any
    algo: str
    run: RunConfig
    timesteps: int
    seed: int
    n_envs: int
    hp: dict[str, Any]
    policy: str
    out: Path


@dataclass
class _Resumed:
    model: Any
    venv: Any
    path: Path
    steps: int
    skipped: list[tuple[Path, str]]
    empty_buffer: bool


def _resume_model(spec: _RunSpec, empty_buffer: bool, log: Callable[[str], None] = print) -> _Resumed:
    """The newest checkpoint of ``spec.out`` that loads, with a training env of its own seed.

    A checkpoint that does not load (truncated, corrupt, or its replay buffer unreadable) is
    skipped with a message naming it. An off-policy model whose replay buffer file is missing is
    a `CheckpointError` unless ``empty_buffer``.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    out = spec.out
    skipped: list[tuple[Path, str]] = []
    for ckpt in checkpoints(out):
        try:
            done = checkpoint_steps(ckpt)
        except CheckpointError as exc:
            skipped.append((ckpt, str(exc).removeprefix(f"{ckpt}: ")))
            log(f"--resume: skipping {ckpt}: {skipped[-1][1]}")
            continue
        # a fresh env seed for the rest of the run, derived from the steps done
        venv = make_train_env(spec.run, spec.n_envs, (spec.seed + done) % (MAX_TRAIN_SEED + 1))
        buf = None
        try:
            model = spec.cls.load(ckpt, env=venv, device="cpu", tensorboard_log=str(out / "tb"))
            if isinstance(model, OffPolicyAlgorithm):
                legacy = ckpt.with_name(ckpt.stem + "_replay_buffer.pkl")  # the name before SB3's
                buf = next((b for b in (replay_buffer_path(ckpt), legacy) if b.exists()), None)
                if buf is not None:
                    model.load_replay_buffer(buf)
        except Exception as exc:  # a damaged file fails in zip, json, pickle or torch code alike
            venv.close()
            what = f"{ckpt}" if buf is None else f"{ckpt} (replay buffer {buf.name})"
            reason = f"does not load ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})"
            skipped.append((ckpt, reason))
            log(f"--resume: skipping {what}: {reason}")
            continue
        off_policy = isinstance(model, OffPolicyAlgorithm)
        if off_policy and buf is None and not empty_buffer:
            venv.close()
            raise CheckpointError(
                f"--resume: {ckpt}: its replay buffer {replay_buffer_path(ckpt).name} is missing; resuming without "
                f"it forgets {done} steps of experience; pass --empty-buffer to resume with an empty replay buffer"
            )
        if off_policy and buf is None:
            log(f"--resume: {ckpt.name} has no replay buffer: resuming with an empty one (--empty-buffer)")
        return _Resumed(model, venv, ckpt, done, skipped, off_policy and buf is None)
    reasons = "; ".join(f"{p.name}: {r}" for p, r in skipped)
    raise NoCheckpointError(
        f"--resume: no checkpoint in {out / 'checkpoints'}" + (f" loads ({reasons})" if skipped else "")
    )


def _train_held(spec: _RunSpec, resume, progress, eval_freq, checkpoint_freq, argv, empty_buffer) -> Path:
    """`train` once ``spec.out`` is held."""
    import copy

    import torch
    from stable_baselines3.common.callbacks import CallbackList

    algo, out, timesteps = spec.algo, spec.out, spec.timesteps
    torch.set_num_threads(1)
    start, done, skipped, emptied = None, 0, [], False
    if resume:
        r = _resume_model(spec, empty_buffer)
        model, venv, start, done, skipped, emptied = r.model, r.venv, r.path, r.steps, r.skipped, r.empty_buffer
        if done >= timesteps:
            print(f"{out}: already at {done} >= {timesteps} steps; nothing to train")
        else:
            used = f"{start.name} (the newest that loads)" if skipped else start.name
            print(f"resuming {used} at {done} steps; training {timesteps - done} more to {timesteps}")
    else:
        venv = make_train_env(spec.run, spec.n_envs, spec.seed)
        # SB3 adds objects (e.g. A2C's optimizer class) to policy_kwargs in place: pass a copy
        model = spec.cls(
            spec.policy,
            venv,
            seed=spec.seed,
            device="cpu",
            tensorboard_log=str(out / "tb"),
            verbose=0,
            **copy.deepcopy(spec.hp),
        )
        _write_run_files(out, algo, spec.run, timesteps, spec.seed, spec.n_envs, spec.hp, spec.policy)
    _append_command(out, argv)
    slots = venv.num_envs  # the multi-agent adapter has one slot per car and copy
    eval_cb = _eval_callback(spec.run, out, eval_freq, slots, resume=start is not None)
    ckpt_cb = rollout_checkpoints(out, checkpoint_freq)
    stop = _interrupt_callback()
    callbacks = CallbackList([c for c in (ckpt_cb, eval_cb, stop) if c is not None])
    remaining = max(0, timesteps - done)
    # Ctrl-C stops cleanly; a handler can only be set from the main thread (train() called from
    # another thread, as a library, keeps the caller's handling)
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
        else:
            # an off-policy model stops before the last step's transitions are stored
            model.num_timesteps = max(done, model.num_timesteps - slots)
        path = save_checkpoint(model, out)
        print(f"interrupted at {model.num_timesteps} trained steps; checkpoint {path} (continue with --resume)")
        venv.close()
        raise KeyboardInterrupt
    elapsed = time.perf_counter() - t0
    final = save_model(model, out / "model.zip")
    save_checkpoint(model, out)
    ran = model.num_timesteps - done
    rate = ran / max(elapsed, 1e-9)
    line = f"{model.num_timesteps} steps; {ran} this run in {elapsed:.1f} s ({rate:.0f} env-steps/s)"
    write_text(out / "train_time.txt", line + "\n")
    accounting = {
        "algo": algo,
        "total_timesteps": timesteps,
        "num_timesteps": model.num_timesteps,
        "resumed_from": None if start is None else str(start.relative_to(out)),
        "steps_from_checkpoint": done,
        "steps_trained": ran,
        "skipped_checkpoints": [{"file": str(p.relative_to(out)), "reason": r} for p, r in skipped],
        "empty_replay_buffer": emptied,
        "train_s": elapsed,
    }
    write_json(out / "train.json", accounting)
    if model.num_timesteps != timesteps and ran:
        print(f"trained {model.num_timesteps} steps for the {timesteps} asked: {algo} trains whole rollouts")
    venv.close()
    return final


def _eval_callback(run: RunConfig, out: Path, eval_freq: int, slots: int, resume: bool):
    """EvalCallback on the fixed validation set; on resume it keeps the earlier history.

    SB3's callback writes ``evaluations.npz`` and ``best_model.zip`` in place; here the history is
    written to a hidden staging name and renamed over ``eval/evaluations.npz``, and the best model
    is saved whole, so that a run killed while writing leaves the previous files intact.
    """
    if run.multi_agent:
        return None  # the validation set is scored by `coalenv evaluate`
    import zipfile

    import numpy as np
    from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
    from stable_baselines3.common.monitor import Monitor

    hist = out / "eval" / "evaluations.npz"
    staging = out / "eval" / ".evaluations-staging"  # np.savez adds .npz

    class SaveBest(BaseCallback):
        def _on_step(self) -> bool:
            save_model(self.model, out / "best" / "best_model.zip")
            return True

    class WholeFileEval(EvalCallback):
        def _on_step(self) -> bool:
            n = len(self.evaluations_timesteps)
            go_on = super()._on_step()
            if len(self.evaluations_timesteps) > n:
                publish(staging.with_name(staging.name + ".npz"), hist)
            return go_on

    eval_env = Monitor(FixedInitialStates(run.make_env(), validation_initial_states(run)))
    cb = WholeFileEval(
        eval_env,
        callback_on_new_best=SaveBest(),
        n_eval_episodes=len(eval_env.env.states),
        eval_freq=max(1, eval_freq // slots),
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
    )
    cb.log_path = str(staging)
    if resume and hist.exists():
        try:
            with np.load(hist) as z:
                cb.evaluations_timesteps = list(z["timesteps"])
                cb.evaluations_results = [list(r) for r in z["results"]]
                cb.evaluations_length = [list(r) for r in z["ep_lengths"]]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            print(f"--resume: {hist}: unreadable ({type(exc).__name__}); the validation history starts afresh")
            cb.evaluations_timesteps, cb.evaluations_results, cb.evaluations_length = [], [], []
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
    saved = {}
    for name in ("args.yml", "config.yml"):
        try:
            saved[name] = yaml.safe_load((out / name).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise CheckpointError(f"--resume: {out / name}: cannot read the run's {name} ({exc})") from None
        if not isinstance(saved[name], dict):
            raise CheckpointError(f"--resume: {out / name}: expected a mapping")
    saved_args, saved_cfg = saved["args.yml"], saved["config.yml"]
    now = {"algo": algo, "env": run.env_id, "seed": seed, "n_envs": n_envs, "policy": policy, "hyperparams": hp}
    diff = [k for k, v in now.items() if saved_args.get(k) != v]
    # compared as configs, not as text: a config.yml written before runs recorded their
    # scenario reads back as the paper's scenario with its platoon and options in full
    try:
        same = RunConfig.from_mapping(saved_cfg) == run
    except ConfigError:
        same = False
    if not same:
        diff.append("config")
    if diff:
        raise ConfigError(f"--resume: {out} was trained with other {diff}; resume with the same arguments")


def _append_command(out: Path, argv: list[str] | None) -> None:
    cmd = argv if argv is not None else sys.argv
    log = out / "command.txt"
    before = log.read_text() if log.exists() else ""
    write_text(log, before + shlex.join(cmd) + "\n")


def _write_run_files(out: Path, algo, run: RunConfig, timesteps, seed, n_envs, hp, policy) -> None:
    write_text(out / "config.yml", yaml.safe_dump(run.to_dict(), sort_keys=False))
    args = {
        "algo": algo,
        "env": run.env_id,
        "timesteps": timesteps,
        "seed": seed,
        "n_envs": n_envs,
        "policy": policy,
        "hyperparams": hp,
    }
    write_text(out / "args.yml", yaml.safe_dump(args, sort_keys=False))
