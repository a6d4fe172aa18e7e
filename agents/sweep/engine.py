"""The driver: run a validated sweep's trials as Ray tasks and record every attempt.

Every trial is one Ray task with one CPU (`run_trial`); Ray runs it on whichever node has a
free CPU. The task returns the trial's folder as an archive, and the driver, the only writer
of ``OUT``, unpacks it into ``OUT/trials/ID/`` and writes ``result.json`` last: a cluster needs
no shared file system. A trial that fails (its own exception, or its worker or node that died)
is submitted once more; `--resume` skips the trials whose ``result.json`` says finished,
without starting Ray when none is left. Why tasks and not Ray Tune: docs/choices.md, section 9.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import socket
import tarfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from coalenv.atomic import check_output_folder, write_json, write_text
from coalenv.errors import RunFolderError, SweepError
from coalenv.runfolder import LOCK_NAME, check_folder_free, claim_folder

from .report import gather
from .spec import Trial, load_sweep
from .trial import THREAD_VARS, TrialFn, run_trial

#: How often a trial is run at most (one retry).
MAX_ATTEMPTS = 2
#: Seconds to wait for a cluster's address to answer before giving up.
CONNECT_TIMEOUT_S = 10.0


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Fail fast (within ``timeout`` s) when a cluster's ``host:port`` does not answer.

    Ray's own connect retries for minutes; this opens one TCP connection first. ``auto``
    (a cluster started on this machine with `ray start`) is left to Ray, which fails at once.
    """
    if address == "auto":
        return
    m = re.fullmatch(r"(?:ray://)?(\[[^\]]+\]|[^:/]+):(\d+)/?", address)
    if not m:
        raise SweepError(f"--address: expected HOST:PORT, ray://HOST:PORT or auto but found {address!r}")
    host, port = m.group(1).strip("[]"), int(m.group(2))
    t0 = time.perf_counter()
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        raise SweepError(
            f"--address {address}: no Ray cluster answers there ({exc.strerror or exc}, after "
            f"{time.perf_counter() - t0:.1f} s); start one with `ray start --head` and pass the address it prints"
        ) from None


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SweepError(
            "sweeps run on Ray, an optional extra: pip install 'coalenv[ray]' (or pip install -e '.[ray]')"
        ) from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None = None, workers: int | None = None):
    """Join the cluster at ``address``, or start a local Ray instance with ``workers`` CPUs
    (default: all of them); an instance already started in this process is used as it is."""
    ray = _import_ray()
    if ray.is_initialized():
        if address is not None or workers is not None:
            raise SweepError("Ray is already initialised in this process: pass neither an address nor workers")
        yield ray
        return
    env_vars = {k: "1" for k in THREAD_VARS}
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "runtime_env": {"env_vars": env_vars}}
    if address is not None:
        if workers is not None:
            raise SweepError("--workers sets the size of a local Ray instance; with --address the cluster decides")
        check_address(address)
        try:
            ray.init(address=address, **kwargs)
        except ConnectionError as exc:
            hint = ""
            if os.environ.get("RAY_AUTH_MODE") != "token":
                hint = (
                    "; if the cluster uses token authentication (`ray start` turns it on since Ray 2.59), set "
                    "RAY_AUTH_MODE=token and the cluster's token (`ray get-auth-token` on the head node: "
                    "RAY_AUTH_TOKEN or ~/.ray/auth_token) here"
                )
            raise SweepError(f"--address {address}: cannot join the Ray cluster ({exc}){hint}") from None
    else:
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise SweepError(f"--workers: expected an integer >= 1 but found {workers!r}")
        ray.init(address="local", num_cpus=workers, **kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()


def _write_json(path: Path, doc: Any) -> None:
    write_json(path, doc, default=str)


def _result_path(out: Path, t: Trial) -> Path:
    return out / "trials" / t.id / "result.json"


def load_result(out: Path, t: Trial) -> dict[str, Any] | None:
    p = _result_path(out, t)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _unpack(out: Path, t: Trial, archive: bytes | None) -> None:
    """Replace the trial's folder with the one that came back from the worker."""
    dest = out / "trials" / t.id
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    if archive:
        with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
            if hasattr(tarfile, "data_filter"):
                tar.extractall(dest, filter="data")
            else:  # pragma: no cover - Python < 3.10.12
                tar.extractall(dest)


@dataclass
class SweepResult:
    out: Path
    results: dict[str, dict[str, Any]]
    """result.json of every trial, by id."""
    ran: list[str]
    """Ids of the trials run by this call (the others were finished before: resume)."""
    written: list[Path]

    @property
    def failed(self) -> list[str]:
        return [i for i, r in self.results.items() if r["status"] != "finished"]


def _holds_sweep(out: Path) -> bool:
    return out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir())


def _check_sweep_folder(out: Path, resume: bool) -> None:
    """Before Ray starts: the folder can be written, no live sweep holds it, and without
    ``resume`` it holds no sweep. Creates nothing."""
    check_output_folder(out, "--out")
    check_folder_free(out, "--out")
    if not resume and _holds_sweep(out):
        raise RunFolderError(f"{out}: holds a sweep already; continue it with --resume or choose another --out")


@contextlib.contextmanager
def _claim_sweep_folder(out: Path, resume: bool):
    """Hold ``out`` for the sweep (`claim_folder`); a sweep that finished into it meanwhile is
    still refused without ``resume``."""
    with claim_folder(out, "--out") as claim:
        if not resume and _holds_sweep(out):
            raise RunFolderError(f"{out}: holds a sweep already; continue it with --resume or choose another --out")
        yield claim


def run_sweep(
    spec: Mapping[str, Any] | str | Path,
    out: str | Path | None = None,
    *,
    address: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    trial_fn: TrialFn | None = None,
    log: Callable[[str], None] = print,
    quick: bool = False,
) -> SweepResult:
    """Validate ``spec``, run its trials as Ray tasks into ``out``, write the tables and plots.

    Joins the cluster at ``address``, or starts a local Ray instance with ``workers`` CPUs (a Ray
    already initialised in this process is used as it is). ``out`` (default ``sweeps/NAME``) is
    held for the sweep (`coalenv.runfolder.claim_folder`) and never overwritten: a sweep folder
    is continued only with ``resume``. ``trial_fn(trial, folder)`` replaces `train_and_evaluate`
    (tests use it to make trials fail). ``quick`` runs the spec with its ``quick`` section merged
    in (`agents.sweep.spec.apply_quick`; default ``out``: ``sweeps/NAME-quick``).
    """
    src = str(spec) if not isinstance(spec, Mapping) else "sweep spec"
    sweep = load_sweep(spec, src, quick=quick)
    out = Path(out) if out is not None else Path("sweeps") / sweep.name
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out}: exists and is not a folder")
    _check_sweep_folder(out, resume)
    done: dict[str, dict[str, Any]] = {}
    if resume:
        for t in sweep.trials:
            r = load_result(out, t)
            if r is not None and r.get("status") == "finished" and r.get("id") == t.id:
                done[t.id] = r
    pending = [t for t in sweep.trials if t.id not in done]
    for note in sweep.notes:
        log(note)
    results = dict(done)
    with contextlib.ExitStack() as stack:
        # Ray first: a bad address or a missing extra leaves no half-made sweep folder behind
        ray = stack.enter_context(ray_session(address, workers)) if pending else None
        stack.enter_context(_claim_sweep_folder(out, resume))
        (out / "trials").mkdir(parents=True, exist_ok=True)
        write_text(out / "spec.yml", yaml.safe_dump(sweep.spec, sort_keys=False))
        planned = [{"id": t.id, "params": t.params} for t in sweep.trials]
        _write_json(out / "sweep.json", {"name": sweep.name, "swept": sweep.swept, "trials": planned})
        log(
            f"sweep {sweep.name}: {len(sweep.trials)} trials"
            + (f", {len(done)} finished before (resume), {len(pending)} to run" if resume else "")
            + f"; writing {out}"
        )
        if pending:
            cache = {k: os.environ[k] for k in ("COALENV_CACHE_DIR",) if k in os.environ}
            results.update(_run_on_ray(ray, pending, out, trial_fn, cache, log))
    ordered = {t.id: results[t.id] for t in sweep.trials}
    written = gather(sweep, ordered, out)
    res = SweepResult(out, ordered, [t.id for t in pending], written)
    for p in written:
        log(f"wrote {p}")
    if res.failed:
        log(f"{len(res.failed)} of {len(ordered)} trials failed (see the failures in {out / 'results.md'})")
    return res


def _run_on_ray(ray, pending: list[Trial], out: Path, trial_fn, env, log) -> dict[str, dict[str, Any]]:
    task = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    by_ref: dict[Any, tuple[Trial, int, float]] = {}
    state: dict[str, dict[str, Any]] = {t.id: {"errors": [], "timings": []} for t in pending}
    results: dict[str, dict[str, Any]] = {}

    def submit(t: Trial, attempt: int) -> None:
        by_ref[task.remote(t, attempt, trial_fn, env)] = (t, attempt, time.time())

    for t in pending:
        submit(t, 1)
    n, k = len(pending), 0
    try:
        while by_ref:
            ready, _ = ray.wait(list(by_ref), num_returns=1)
            ref = ready[0]
            t, attempt, submitted = by_ref.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died, or the task could not run
                outcome = {"ok": False, "attempt": attempt, "error": f"{type(exc).__name__}: {exc}".strip()}
                outcome["traceback"] = str(exc)
            res = _record_attempt(out, t, attempt, outcome, state[t.id], submitted)
            if res is None:
                first = outcome["error"].splitlines()[0]
                log(f"  trial {t.id} failed (attempt {attempt} of {MAX_ATTEMPTS}), retrying: {first}")
                submit(t, attempt + 1)
                continue
            k += 1
            results[t.id] = res
            if outcome["ok"]:
                wall = outcome["timings"].get("wall_s", 0.0)
                log(f"[{k}/{n}] {t.id}: total cost {outcome['metrics']['total']:.1f} ({wall:.1f} s)")
            else:
                log(f"[{k}/{n}] {t.id}: FAILED after {attempt} attempts: {outcome['error'].splitlines()[0]}")
    except KeyboardInterrupt:
        for ref in by_ref:
            ray.cancel(ref, force=True)
        log(f"interrupted: {len(results)} trials recorded; continue with --resume")
        raise
    return results


def _record_attempt(out: Path, t: Trial, attempt: int, outcome: dict, st: dict, submitted: float) -> dict | None:
    """Unpack an attempt's folder into ``OUT/trials/ID`` and write its result.json; returns the
    result, or None when the attempt failed and another one is due (result.json says retrying)."""
    st["timings"].append({"attempt": attempt, "node": outcome.get("node"), **outcome.get("timings", {})})
    _unpack(out, t, outcome.pop("archive", None))
    if not outcome["ok"]:
        st["errors"].append({"attempt": attempt, "error": outcome["error"], "traceback": outcome["traceback"]})
    if not outcome["ok"] and attempt < MAX_ATTEMPTS:
        _write_json(_result_path(out, t), _result(t, "retrying", attempt, st, outcome))
        return None
    res = _result(t, "finished" if outcome["ok"] else "failed", attempt, st, outcome)
    res["submitted"], res["recorded"] = submitted, time.time()
    _write_json(_result_path(out, t), res)
    return res


def _result(t: Trial, status: str, attempts: int, st: dict, outcome: dict) -> dict[str, Any]:
    return {
        "id": t.id,
        "status": status,
        "attempts": attempts,
        "params": t.params,
        "metrics": outcome.get("metrics") if outcome.get("ok") else None,
        "error": None if outcome.get("ok") else outcome.get("error"),
        "errors": st["errors"],
        "timings": st["timings"],
        "host": outcome.get("host"),
        "pid": outcome.get("pid"),
        "node": outcome.get("node"),
        "trial": t.definition(),
    }
