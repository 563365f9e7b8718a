"""Starting fleet processes (robot clients, aggregators) from tools such as the demo and benchmarks."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path


class ExecutableNotFound(LookupError):
    """No such package in the ament index, or no such executable in it."""


def resolve_executable(package: str, executable: str) -> Path:
    """Find `<prefix>/lib/<package>/<executable>` through the ament index, as `ros2 run` does."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError:
        raise ExecutableNotFound(f"package '{package}' not found in the ament index "
                                 f"(AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH', '')})") from None
    path = prefix / "lib" / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        available = sorted(p.name for p in (prefix / "lib" / package).glob("*")) \
            if (prefix / "lib" / package).is_dir() else []
        raise ExecutableNotFound(f"no executable '{executable}' in package '{package}' "
                                 f"(available: {', '.join(available) or 'none'})")
    return path


def ros_param_value(value) -> str:
    """A parameter value as the YAML that `-p name:=value` expects; strings stay strings."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(ros_param_value(v) for v in value) + "]"
    text = str(value)
    return "'" + text.replace("'", "''") + "'"


def ros_params(**params) -> list[str]:
    return [a for key, value in params.items() for a in ("-p", f"{key}:={ros_param_value(value)}")]


def ros_args(namespace: str | None = None, node_name: str | None = None, **params) -> list[str]:
    remap = ["-r", f"__ns:={namespace}"] if namespace else []
    remap += ["-r", f"__node:={node_name}"] if node_name else []
    return ["--ros-args", *remap, *ros_params(**params)]


def start_node(package: str, executable: str, log_path: Path, env: dict | None = None,
               namespace: str | None = None, node_name: str | None = None, **params) -> subprocess.Popen:
    log_path.parent.mkdir(parents=True, exist_ok=True)
    exe = resolve_executable(package, executable)
    with open(log_path, "wb") as log:
        return subprocess.Popen([str(exe), *ros_args(namespace, node_name, **params)], stdout=log,
                                stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env or dict(os.environ), start_new_session=True)


def start_robot_client(client_id: str, client_app: str, log_dir: Path, env: dict | None = None,
                       node_config: str = "", **params) -> subprocess.Popen:
    return start_node("flame_client", "robot_client", log_dir / f"{client_id}.log", env=env,
                      namespace=f"/{client_id}", client_id=client_id, client_app=client_app,
                      node_config=node_config, **params)


def stop_all(processes: list[subprocess.Popen], timeout: float = 5.0) -> None:
    """Stop every process and its session's other processes (each was started a session leader)."""
    for p in processes:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    for p in processes:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill_group(p.pid)
            p.wait()
    # With its leader gone, what is left of a group is orphaned: a crashed aggregator's rollout workers, or
    # multiprocessing's resource tracker, which ignores SIGINT and lingers until it notices.
    for p in processes:
        _kill_group(p.pid)


def _kill_group(pgid: int) -> None:
    # The kernel keeps a process-group id from being reused while any member lives, so this reaches only
    # what the leader left, or nothing.
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
