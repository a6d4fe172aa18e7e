"""The ``coalenv`` console command: the core subcommands plus ``train`` and ``evaluate``."""

from __future__ import annotations

import argparse
import sys

from coalenv import cli as core_cli
from coalenv.scenarios import names as scenario_names

from .common import ALGOS, ENV_IDS

SCENARIO_HELP = (
    f"a scenario ({', '.join(scenario_names())}): its platoon and env options, which --config updates "
    "(default: the config's scenario, else paper)"
)


def cmd_train(args: argparse.Namespace) -> int:
    import inspect

    from coalenv.atomic import check_output_file, write_json

    from .common import check_env_id, check_name, check_scenario
    from .train import train

    check_name("algorithm", args.algo, ALGOS)
    if args.env_id is not None:
        check_env_id(args.env_id)
    if getattr(args, "scenario", None) is not None:
        check_scenario(args.scenario)
    if args.json:
        check_output_file(args.json, ".json", "--json")  # before training, not after
    # the options are named after train()'s parameters; an option not given keeps train()'s default
    given = {name: getattr(args, name) for name in inspect.signature(train).parameters if hasattr(args, name)}
    path = train(**given, argv=["coalenv", *sys.argv[1:]] if argv_is_cli() else None)
    print(f"wrote {path}")
    if args.json:
        import json
        from pathlib import Path

        import numpy as np

        out = Path(args.out)
        summary = {"model": str(path), "train": (out / "train_time.txt").read_text().strip()}
        summary["steps"] = json.loads((out / "train.json").read_text())
        hist = out / "eval" / "evaluations.npz"
        if hist.exists():
            with np.load(hist) as z:
                summary["validation"] = {
                    "timesteps": z["timesteps"].tolist(),
                    "mean_reward": z["results"].mean(axis=1).tolist(),
                }
        print(f"wrote {write_json(args.json, summary)}")
    return 0


def argv_is_cli() -> bool:
    return bool(sys.argv) and sys.argv[0].endswith("coalenv")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .common import RunConfig
    from .evaluate import check_outputs, evaluate, markdown_table, write_outputs

    run = RunConfig.from_file(args.config, scenario=args.scenario)
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    check_outputs(args.json, args.plots)  # before the episodes, not after
    doc = evaluate(names, run, episodes=args.episodes, seed=args.seed)
    print(markdown_table(doc))
    for p in write_outputs(doc, args.json, args.plots):
        print(f"wrote {p}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from coalenv.errors import SweepError

    from .sweep import run_sweep

    if (args.spec is None) == (args.spec_path is None):
        raise SweepError("sweep: give the spec once, as SPEC or as --spec SPEC")
    spec = args.spec or args.spec_path
    res = run_sweep(spec, args.out, address=args.address, workers=args.workers, resume=args.resume, quick=args.quick)
    return 1 if res.failed else 0


def add_agent_commands(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("train", help="train a Stable-Baselines3 switcher (RL extra)")
    keep = argparse.SUPPRESS  # not given: train()'s own default
    t.add_argument("--algo", required=True, help=f"one of {', '.join(ALGOS)}")
    t.add_argument(
        "--env",
        dest="env_id",
        metavar="ENV",
        help=f"one of {', '.join(ENV_IDS)}, or a scenario's id (coalenv/Platoon-<Tag>-v0, coalenv/PlatoonMA-<Tag>-v1; "
        "default: the config's env_id, else Platoon-v0)",
    )
    t.add_argument("--scenario", default=keep, help=SCENARIO_HELP)
    t.add_argument(
        "--config", default=keep, help="run config .yml/.json: {platoon: PlatoonConfig fields, env: EnvOptions fields}"
    )
    t.add_argument("--timesteps", type=int, required=True, help="total env steps (decisions)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--n-envs", type=int, default=keep, help="parallel envs (default: from the hyperparameters)")
    t.add_argument("--hyperparams", default=keep, help="yaml keyed by env id (default agents/hyperparams/ALGO.yml)")
    t.add_argument("--out", required=True, help="run folder: model, checkpoints, logs, config.yml, args.yml")
    t.add_argument("--resume", action="store_true", default=keep, help="continue from the last checkpoint in --out")
    t.add_argument("--eval-freq", type=int, default=keep, help="env steps between validation runs")
    t.add_argument("--checkpoint-freq", type=int, default=keep, help="env steps between checkpoints")
    t.add_argument("--no-progress", dest="progress", action="store_false", default=keep, help="no progress bar")
    t.add_argument(
        "--empty-buffer",
        action="store_true",
        default=keep,
        help="with --resume: let an off-policy (DQN) run whose replay buffer file is missing resume with an empty one",
    )
    t.add_argument("--json", help="write a summary (steps, time, validation curve) to this .json")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="score policies on the same held-out initial conditions")
    e.add_argument(
        "--policies",
        default="lmi,centralized,decentralized,random,oracle",
        help="comma-separated: lmi (lmi:box, lmi:ellipsoid pick its worst case), centralized, decentralized, "
        "random, oracle (oracle:D looks D periods ahead), hindsight (the cheapest schedule of each episode, "
        "an exact bound; hindsight:paper keeps the paper's condition, hindsight:B a certificate budget B), "
        "or paths to trained models",
    )
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0, help="selects the held-out set (never used in training)")
    e.add_argument("--config", help="run config .yml/.json (platoon and env options)")
    e.add_argument("--scenario", help=SCENARIO_HELP)
    e.add_argument("--json", help="write JSON to this .json, and the CSV and markdown table beside it (.csv, .md)")
    e.add_argument("--plots", help="write the plots to this folder")
    e.set_defaults(func=cmd_evaluate)
    add_bench_command(sub)


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers but found {text!r}") from None


def cmd_bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from coalenv.atomic import check_output_file, check_output_folder, write_json

    from .bench import run_bench

    check_output_folder(args.out, "--out")
    if args.json:
        check_output_file(args.json, ".json", "--json")
    design = args.sizes if args.design_sizes is None else args.design_sizes
    design = [n for n in design if n <= args.design_max_n]
    result = run_bench(
        args.sizes,
        design,
        Path(args.out),
        processes=args.processes,
        repeats=args.repeats,
        ppo_steps=args.ppo_steps,
        env_steps=args.env_steps,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        synthetic_sizes=args.synthetic_sizes,
    )
    print(f"wrote {Path(args.out) / 'scaling.md'} (and .json, .png)")
    if args.json:
        print(f"wrote {write_json(args.json, result)}")
    return 0


def add_bench_command(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="scaling in N: design, decision, env and PPO speed (table and plot)")
    b.add_argument("--sizes", type=_int_list, default=[2, 3, 4, 5, 6, 7, 8], help="platoon sizes N (2..10)")
    b.add_argument("--design-sizes", type=_int_list, help="sizes to design from scratch (default: --sizes)")
    b.add_argument("--design-max-n", type=int, default=8, help="skip the from-scratch design above this N (default 8)")
    b.add_argument(
        "--synthetic-sizes",
        type=_int_list,
        default=[],
        help="sizes timed only for decisions, on random certificates of the real shapes (e.g. 10)",
    )
    b.add_argument("--processes", type=int, default=2, help="design worker processes (default 2)")
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--ppo-steps", type=int, default=8192, help="PPO steps per N (0 = skip)")
    b.add_argument("--env-steps", type=int, default=2000)
    b.add_argument("--out", default="benchmarks/results", help="folder for scaling.md/.json/.png")
    b.add_argument("--cache-dir", help="gain tables for the non-design columns (default benchmarks/runs/cache)")
    b.add_argument("--json", help="also write the results here")
    b.set_defaults(func=cmd_bench)

    s = sub.add_parser("sweep", help="a grid or random search of train-plus-evaluate trials on Ray (Ray extra)")
    s.add_argument("spec_path", nargs="?", metavar="SPEC", help="sweep spec .yml/.json (or --spec SPEC)")
    s.add_argument("--spec", help="sweep spec .yml/.json: trial defaults, variants, grid, search (see README)")
    s.add_argument("--quick", action="store_true", help="merge the spec's quick section over it: a smaller run")
    s.add_argument("--out", help="sweep folder (default sweeps/NAME, NAME-quick with --quick): trials/ID/, results.md")
    s.add_argument("--address", help="join this Ray cluster (HOST:PORT, ray://HOST:PORT or auto); default: start one")
    s.add_argument("--workers", type=int, help="CPUs of the local Ray instance (default: all; not with --address)")
    s.add_argument("--resume", action="store_true", help="continue in --out: skip the trials that finished")
    s.set_defaults(func=cmd_sweep)


def main(argv: list[str] | None = None) -> int:
    return core_cli.main(argv, extra=add_agent_commands)


if __name__ == "__main__":
    sys.exit(main())
