"""The `flame` command line (the bash wrapper `./flame` bootstraps, then calls this)."""

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path

from flame_bringup.probes import add_probe_parser

REPO_ROOT = Path(os.environ.get("FLAME_ROOT", Path.cwd()))
DEFAULT_REPEATS = 5
SCHEDULE_REPEATS = 2  # a repeat of `bench schedule` takes minutes


def cmd_run(args: argparse.Namespace) -> int:
    from flame_bringup.processes import ExecutableNotFound, resolve_executable

    try:
        path = resolve_executable(args.package, args.executable)
    except ExecutableNotFound as err:
        raise SystemExit(f"flame run: {err}") from None
    os.execv(str(path), [str(path), *args.args])


FAST_TIER = ["-m", "not slow"]  # tests marked slow run only with --all (pytest.ini)


def pytest_command(pytest_args: list[str]) -> list[str]:
    """pytest's arguments for `./flame test ARGS`: the fast tier, or with --all every test; a run that
    picks its own tests (a path, a node id, -m or -k) gets just those."""
    args = list(pytest_args)
    if "--all" in args:
        args.remove("--all")
        return args
    picks_its_own = any(a in ("-m", "-k") or a.startswith(("tests", "-m=", "-k=")) for a in args)
    return args if picks_its_own else [*FAST_TIER, *args]


def cmd_test(args: argparse.Namespace) -> int:
    command = [sys.executable, "-m", "pytest", *pytest_command(args.pytest_args)]  # pytest.ini names tests/
    code = subprocess.call(command, cwd=REPO_ROOT)
    if code == 5:
        print("flame test: pytest collected no tests; that is a failure", file=sys.stderr)
        return 1
    return code


def _stopping_the_fleet_on_sigterm(run, args: argparse.Namespace) -> int:
    """Run a command that starts a fleet of processes; SIGTERM, like Ctrl-C, stops them all
    (each lives in its own session, so nothing else would)."""
    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        return run(args)
    except KeyboardInterrupt:
        print("\nflame: interrupted; the fleet's processes were stopped", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def cmd_demo(args: argparse.Namespace) -> int:
    from flame_bringup.demo import run_demo

    return _stopping_the_fleet_on_sigterm(run_demo, args)


def cmd_experiment(args: argparse.Namespace) -> int:
    from flame_bringup.experiment import run_experiment

    return _stopping_the_fleet_on_sigterm(run_experiment, args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.suite == "schedule":
        from flame_learning.bench_schedule import run_schedule_benchmark

        return run_schedule_benchmark(tuple(args.at_once_fleets), args.repeats or SCHEDULE_REPEATS)
    args.repeats = args.repeats or DEFAULT_REPEATS
    if args.suite == "transport":
        from flame_bringup.bench_transport import run_transport_benchmark

        return run_transport_benchmark(args)
    if args.suite == "fleet":
        from flame_bringup.bench_fleet import run_fleet_benchmark

        return run_fleet_benchmark(args)
    if args.suite == "record":
        from flame_bringup.bench_record import run_record_benchmark

        return _stopping_the_fleet_on_sigterm(run_record_benchmark, args)
    if args.suite == "train":
        from flame_learning.bench import run_train_benchmark

        return run_train_benchmark(args.repeats)
    if args.suite == "rollout":
        from flame_learning.bench_rollout import run_rollout_benchmark

        return run_rollout_benchmark(args.task, repeats=args.repeats)
    from flame_bringup.bench_sim import run_sim_node_benchmark

    return run_sim_node_benchmark()


def cmd_keys(args: argparse.Namespace) -> int:
    from flame_transport.trust import TrustError, generate_keys

    robots = args.robots or [f"robot_{i}" for i in range(args.count)]
    try:
        written = generate_keys(args.out, robots)
    except TrustError as err:
        raise SystemExit(f"flame keys: {err}") from None
    print(f"wrote {len(written)} files to {args.out}: keys of the aggregator and {len(robots)} robot(s), and the "
          f"allow-list {args.out / 'authorized_keys.yaml'}")
    return 0


def cmd_pictures(args: argparse.Namespace) -> int:
    from flame_sim.pictures import render_episode, render_grid
    from flame_sim.tasks import TASKS

    tasks = args.tasks or list(TASKS)
    if args.kind == "grid":
        out = render_grid(tasks, args.envs, args.out or Path("runs/pictures/first_frames.png"))
        print(f"wrote {out}")
        return 0
    for task in tasks:
        out, ok = render_episode(task, args.envs[0], args.seed,
                                 (args.out or Path("runs/pictures")) / f"{task}_env{args.envs[0]}.gif")
        print(f"wrote {out} ({'success' if ok else 'FAILED'})")
    return 0


def cmd_envs(args: argparse.Namespace) -> int:
    from flame_sim.envs import make_index

    try:
        text = json.dumps(make_index(args.task, args.count, args.seed), indent=1)
    except ValueError as err:
        raise SystemExit(f"flame envs: {err}") from None
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
        print(f"wrote {args.count} {args.task} environments to {args.out}", file=sys.stderr)
    else:
        print(text)
    return 0


def cmd_experts(args: argparse.Namespace) -> int:
    from flame_sim.evaluate_experts import print_expert_table

    return print_expert_table(args.tasks, args.episodes, args.seed)


def cmd_views(args: argparse.Namespace) -> int:
    from flame_bringup.presets import PRESETS
    from flame_sim.camera_view import coverage_table, view_coverage
    from flame_sim.tasks import TASKS

    if args.envs is None:
        if args.preset not in PRESETS:
            raise SystemExit(f"flame views: no preset {args.preset!r}; presets: {', '.join(PRESETS)}")
        preset = PRESETS[args.preset]
        args.envs = preset.train_envs + preset.evaluation.validation_env_ids + preset.evaluation.test_env_ids
    views = []
    for task in args.tasks or list(TASKS):
        try:
            views += view_coverage(task, args.envs, args.episodes)
        except (KeyError, ValueError) as err:
            raise SystemExit(f"flame views: {err}") from None
        print(f"{task}: {len(args.envs)} environments × {args.episodes} episode(s) measured", file=sys.stderr)
    print(coverage_table(views))
    return 0


def cmd_check_robot(args: argparse.Namespace) -> int:
    from flame_bringup.check_robot import check_robot, print_checks

    return print_checks(args.namespace, check_robot(args.namespace, move=args.move, timeout=args.timeout))


def add_run_options(parser: argparse.ArgumentParser, sweep: bool = False) -> None:
    """What `demo` and `experiment` share: the preset, the demonstrations, and a flag per knob
    (flame_bringup.presets; in `experiment`, an axis knob takes several values)."""
    from flame_bringup.presets import PRESETS, WALL_TIMES, add_knob_options

    parser.add_argument("--preset", choices=list(PRESETS), default="default",
                        help="; ".join(f"{name}: {WALL_TIMES[name]}" for name in PRESETS))
    parser.add_argument("--bags", default="bags", help="demonstration folder, reused across runs (default bags/)")
    parser.add_argument("--eval-over-ros", action="store_true",
                        help="online evaluation through a sim node over ROS 2 instead of in the aggregator's process")
    parser.add_argument("--seed", type=int, default=0)
    add_knob_options(parser.add_argument_group("knobs (default: the preset's)"), sweep=sweep)


def _add_demo(sub) -> None:
    demo = sub.add_parser("demo", help="the FLAME benchmark end to end: record demos, federate, evaluate, report")
    demo.add_argument("--out", type=Path, default=None, help="run folder (default runs/<timestamp>)")
    demo.add_argument("--task", default=None, help="one of the four FLAME tasks (default: the preset's)")
    demo.add_argument("--strategy", default=None, help="a Flower strategy name (default: the preset's)")
    demo.add_argument("--strategy-args", default=None,
                      help="""JSON arguments of the strategy, e.g. '{"server_momentum": 0.9}'""")
    add_run_options(demo)
    demo.set_defaults(func=cmd_demo)


def _add_experiment(sub) -> None:
    from flame_bringup.presets import ATTACK_HELP

    experiment = sub.add_parser("experiment", help="the grid methods x tasks (Table II) and ablation curves (Fig. 5)")
    experiment.add_argument("--tasks", nargs="+", required=True)
    experiment.add_argument("--strategies", nargs="+", default=["fedavg"])
    experiment.add_argument("--strategy-args", type=json.loads, default={},
                            help="""JSON object: strategy name -> its arguments, """
                                 """e.g. '{"fedavgm": {"server_momentum": 0.9}}'""")
    experiment.add_argument("--out", type=Path, default=None, help="experiment folder (default runs/experiment-<ts>)")
    experiment.add_argument("--table-only", action="store_true",
                            help="run nothing: tabulate the grid's cells finished in --out, name the others")
    experiment.add_argument("--attacks", nargs="+", default=None,
                            help=f"an axis of attacks, e.g. none sign_flip noise: {ATTACK_HELP}")
    experiment.add_argument("--seeds", nargs="+", type=int, default=None,
                            help="an axis of run seeds, e.g. 0 1 2: each changes the training and the evaluation's "
                                 "rollouts, not the environments; the tables give the mean over seeds with a 95 %% "
                                 "confidence interval")
    add_run_options(experiment, sweep=True)
    experiment.set_defaults(func=cmd_experiment)


def _add_robot_tools(sub) -> None:
    check = sub.add_parser("check-robot", help="check a running robot driver against the robot contract")
    check.add_argument("--namespace", required=True, help="the robot's namespace, e.g. /robot_1")
    check.add_argument("--move", action="store_true",
                       help="also turn the wrist (joint 7) by about 0.1 rad and back, slowly")
    check.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the robot's first state")
    check.set_defaults(func=cmd_check_robot)

    keys = sub.add_parser("keys", help="Ed25519 keys for an authenticated fleet")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    generate = keys_sub.add_parser("generate", help="a key pair per robot and for the aggregator, and the allow-list")
    generate.add_argument("--out", type=Path, required=True, help="folder for the key files (created)")
    who = generate.add_mutually_exclusive_group(required=True)
    who.add_argument("--robots", nargs="+", help="robot client ids")
    who.add_argument("--count", type=int, help="N robots named robot_0 … robot_{N-1}")
    generate.set_defaults(func=cmd_keys)


def _add_scene_tools(sub) -> None:
    envs = sub.add_parser("envs", help="write the environment index (JSON) of a task")
    envs.add_argument("--task", required=True)
    envs.add_argument("--count", type=int, default=420)
    envs.add_argument("--seed", type=int, default=0)
    envs.add_argument("--out", type=Path, default=None, help="file to write (default: standard output)")
    envs.set_defaults(func=cmd_envs)

    experts = sub.add_parser("experts", help="success rate of the scripted experts, per task")
    experts.add_argument("--tasks", nargs="+", default=None)
    experts.add_argument("--episodes", type=int, default=50)
    experts.add_argument("--seed", type=int, default=0)
    experts.set_defaults(func=cmd_experts)

    views = sub.add_parser("views", help="how often the front camera shows each task's objects at an episode's start")
    views.add_argument("--tasks", nargs="+", default=None)
    views.add_argument("--envs", nargs="+", type=int, default=None, help="default: the preset's train, validation "
                       "and test environments")
    views.add_argument("--preset", default="default", help="whose environments, where --envs is not given")
    views.add_argument("--episodes", type=int, default=2, help="per environment (demonstrations or rollouts)")
    views.set_defaults(func=cmd_views)

    pictures = sub.add_parser("pictures", help="first-frame grid (PNG) or expert episodes (GIF)")
    pictures.add_argument("kind", choices=["grid", "episode"])
    pictures.add_argument("--tasks", nargs="+", default=None)
    pictures.add_argument("--envs", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    pictures.add_argument("--seed", type=int, default=0)
    pictures.add_argument("--out", type=Path, default=None, help="PNG file (grid) or folder (episode)")
    pictures.set_defaults(func=cmd_pictures)


def _add_bench(sub) -> None:
    bench = sub.add_parser("bench", help="speed benchmarks")
    bench.add_argument("suite", choices=["transport", "fleet", "sim", "train", "rollout", "record", "schedule"])
    bench.add_argument("--clients", type=int, default=20, help="clients in the FedAvg round benchmark")
    bench.add_argument("--repeats", type=int, default=None,
                       help=f"default {DEFAULT_REPEATS} ({SCHEDULE_REPEATS} for schedule: a repeat takes minutes)")
    bench.add_argument("--flower-clients", type=int, nargs="*", default=[2, 10],
                       help="client counts to run under Flower's deployment engine beside FLAME-ROS (transport; "
                            "none: skip it)")
    bench.add_argument("--robots-per-host", type=int, default=0,
                       help="robots per fleet host process in the rounds (transport; 0: a process per robot)")
    bench.add_argument("--robots", type=int, nargs="+", default=[20, 100, 400], help="fleet sizes (fleet)")
    bench.add_argument("--per-host", type=int, default=100, help="robots per fleet host process (fleet)")
    bench.add_argument("--rounds", type=int, default=2, help="rounds per fleet size (fleet)")
    bench.add_argument("--image-size", type=int, default=64, help="the policy whose weights travel (fleet)")
    bench.add_argument("--task", default="close_box", help="the FLAME task rolled out (rollout)")
    bench.add_argument("--at-once-fleets", type=int, nargs="+", default=[8, 20],
                       help="robots training on this machine together (schedule)")
    bench.add_argument("--train-envs", type=int, default=4, help="training environments to record (record)")
    bench.add_argument("--demos", type=int, default=4, help="demonstrations per training environment (record)")
    bench.add_argument("--held-out-envs", type=int, default=6, help="held-out environments to record (record)")
    bench.add_argument("--held-out-demos", type=int, default=1, help="demonstrations per held-out environment "
                       "(record)")
    bench.add_argument("--pairs", type=int, default=0, help="pairs recording at once the new way; 0: "
                       "recording.PAIRS_PER_CORE per usable core (record)")
    bench.set_defaults(func=cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flame",
                                     description="FLAME-ROS: federated imitation learning on a ROS 2 fleet.")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="start an executable the way `ros2 run` does")
    run.add_argument("package")
    run.add_argument("executable")
    run.add_argument("args", nargs=argparse.REMAINDER, help="passed on, --ros-args included")
    run.set_defaults(func=cmd_run)

    test = sub.add_parser("test", help="the fast test tier; --all runs every test (other arguments go to pytest)")
    test.add_argument("pytest_args", nargs=argparse.REMAINDER)
    test.set_defaults(func=cmd_test)

    _add_demo(sub)
    _add_experiment(sub)
    _add_robot_tools(sub)
    _add_scene_tools(sub)
    _add_bench(sub)
    add_probe_parser(sub)  # ./flame probe NAME …: flame_bringup/probes/
    return parser


def main(argv: list[str] | None = None) -> int:
    from flame_transport.provenance import COMMAND_ENV

    argv = sys.argv[1:] if argv is None else argv
    # Every process this command starts inherits it: a run folder names the command that made it.
    os.environ.setdefault(COMMAND_ENV, shlex.join(["./flame", *argv]))
    # Everything after `test` goes to pytest and after `run PKG EXE` to the node, verbatim.
    if argv[:1] == ["test"]:
        return cmd_test(argparse.Namespace(pytest_args=argv[1:]))
    if argv[:1] == ["run"] and len(argv) >= 3:
        return cmd_run(argparse.Namespace(package=argv[1], executable=argv[2], args=argv[3:]))
    args = build_parser().parse_args(argv)
    return args.func(args) or 0


if __name__ == "__main__":
    from flame_transport.memory import restart_with_huge_pages

    restart_with_huge_pages()  # the benchmarks' aggregators run in this process; every node it starts inherits it
    sys.exit(main())
