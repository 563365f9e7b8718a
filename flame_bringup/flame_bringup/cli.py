"""The `flame` command line (the bash wrapper `./flame` bootstraps, then calls this)."""

import argparse
import os
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(os.environ.get("FLAME_ROOT", Path.cwd()))


def resolve_executable(package: str, executable: str) -> Path:
    """Find `<prefix>/lib/<package>/<executable>` through the ament index, as `ros2 run` does."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError:
        raise SystemExit(f"flame run: package '{package}' not found in the ament index "
                         f"(AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')})")
    path = prefix / "lib" / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        available = sorted(p.name for p in (prefix / "lib" / package).glob("*")) \
            if (prefix / "lib" / package).is_dir() else []
        raise SystemExit(f"flame run: no executable '{executable}' in package '{package}' "
                         f"(available: {', '.join(available) or 'none'})")
    return path


def cmd_run(args: argparse.Namespace) -> int:
    path = resolve_executable(args.package, args.executable)
    os.execv(str(path), [str(path), *args.args])


def cmd_test(args: argparse.Namespace) -> int:
    command = [sys.executable, "-m", "pytest", *args.pytest_args]  # pytest.ini names tests/
    code = subprocess.call(command, cwd=REPO_ROOT)
    if code == 5:
        print("flame test: pytest collected no tests; that is a failure", file=sys.stderr)
        return 1
    return code


def cmd_demo(args: argparse.Namespace) -> int:
    from flame_bringup.demo import run_demo

    return run_demo(args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.suite == "transport":
        from flame_bringup.bench_transport import run_benchmark

        return run_benchmark(args)
    raise SystemExit(f"flame bench: unknown suite '{args.suite}' (available: transport)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flame", description="FLAME-ROS: federated imitation learning on a ROS 2 fleet.")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="start an executable the way `ros2 run` does")
    run.add_argument("package")
    run.add_argument("executable")
    run.add_argument("args", nargs=argparse.REMAINDER, help="passed on, --ros-args included")
    run.set_defaults(func=cmd_run)

    test = sub.add_parser("test", help="run the test suite (extra arguments go to pytest)")
    test.add_argument("pytest_args", nargs=argparse.REMAINDER)
    test.set_defaults(func=cmd_test)

    demo = sub.add_parser("demo", help="a live federation: aggregator and robot clients as separate processes")
    demo.add_argument("--clients", type=int, default=3)
    demo.add_argument("--rounds", type=int, default=3)
    demo.add_argument("--strategy", default="fedavg")
    demo.add_argument("--out", type=Path, default=None, help="run folder (default runs/<timestamp>)")
    demo.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="speed benchmarks")
    bench.add_argument("suite", choices=["transport"])
    bench.add_argument("--clients", type=int, default=20, help="clients in the FedAvg round benchmark")
    bench.add_argument("--repeats", type=int, default=5)
    bench.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Everything after `test` goes to pytest and after `run PKG EXE` to the node, verbatim.
    if argv[:1] == ["test"]:
        return cmd_test(argparse.Namespace(pytest_args=argv[1:]))
    if argv[:1] == ["run"] and len(argv) >= 3:
        return cmd_run(argparse.Namespace(package=argv[1], executable=argv[2], args=argv[3:]))
    args = build_parser().parse_args(argv)
    return args.func(args) or 0


if __name__ == "__main__":
    sys.exit(main())
