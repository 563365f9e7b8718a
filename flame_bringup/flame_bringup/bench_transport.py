"""Transport benchmark: the paper's 8.7 M-parameter policy between aggregator and robot clients.

    ./flame bench transport [--clients 20] [--repeats 5]

1. Round trip of the model aggregator -> client -> aggregator (one client, weights inline in
   the goal and the result), against a raw loopback TCP echo of the same bytes, same run; then
   the same with a client whose Fast DDS segment is sized to the model (FLAME_DDS_SEGMENT_MB, as
   `./flame demo` starts robots) against the shipped profile's 256 MB, and the RAM each maps.
2. FedAvg rounds with N clients (segments sized) whose training is trivial: the first (where the aggregator
   meets each robot), then the median of `--repeats` more, split into serialization, transport and
   aggregation, against raw TCP moving the same bytes to and from N peers.
3. What authentication adds per message (Ed25519 signing and checking, flame_transport.trust),
   against the checksum every message is verified with anyway and against the round trip; and what
   sealing the weights adds (AES-256-GCM, flame_transport.confidentiality) to encoding and decoding a
   model-carrying message, against the same message in clear; the model's bytes hashed with sha256
   (records' and messages' digest before) against BLAKE3 (now), and a reply sent inline against by reference.
4. Flower's own deployment engine (SuperLink + SuperNodes over gRPC/HTTP, insecure, loopback;
   flame_bringup.flower_deployment) running the same FedAvg rounds of the same ServerApp logic, toy
   ClientApp and payload, for each of `--flower-clients` (default: 2 and 10), each Flower round
   interleaved with a FLAME-ROS round of as many robots and a raw TCP exchange of the same bytes.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
import yaml
from blake3 import blake3
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from flwr.serverapp.strategy import FedAvg
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from flame_bringup.flower_deployment import FlowerDeployment
from flame_bringup.processes import start_node, start_robot_client, stop_all
from flame_learning.policy import BCPolicy, num_parameters
from flame_msgs.action import Instruction
from flame_msgs.msg import Heartbeat, Update
from flame_server.aggregator import AggregatorNode
from flame_transport.codec import (
    Route,
    decode_message,
    encode_message,
    message_checksum,
    read_record_cdr,
    record_cdr,
    record_envelope,
    reference,
    sealed_array_records,
    tensors_digest,
    wire_record,
)
from flame_transport.dds_shared_memory import SEGMENT_ENV, segment_env
from flame_transport.flower_compat import SUPERLINK_NODE_ID, observe_aggregation, set_task_identity
from flame_transport.memory import keep_large_buffers
from flame_transport.node_runner import SPINNER_STOP_S, spin_serving
from flame_transport.trust import (
    Signer,
    aggregator_parameters,
    generate_keys,
    heartbeat_refusal,
    instruction_refusal,
    load_private_key,
    reply_refusal,
    sign_heartbeat,
    sign_instruction,
    sign_reply,
)

TOY_APP = "flame_client.apps.toy:app"  # trivial training: what is measured is the transport
ECHO_SERVER = r"""
import socket, sys
size, peers = int(sys.argv[1]), int(sys.argv[2])
srv = socket.socket(); srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
srv.bind(("127.0.0.1", 0)); srv.listen(peers); print(srv.getsockname()[1], flush=True)
conns = [srv.accept()[0] for _ in range(peers)]
buf = bytearray(size)
while True:
    for c in conns:
        view, got = memoryview(buf), 0
        while got < size:
            n = c.recv_into(view[got:])
            if not n:
                sys.exit(0)
            got += n
        c.sendall(buf)
"""


def _recv_exact(sock: socket.socket, buf: bytearray) -> None:
    view, got = memoryview(buf), 0
    while got < len(buf):
        got += sock.recv_into(view[got:])


class TcpEcho:
    """`peers` echo connections in another process: the raw-loopback baseline."""

    def __init__(self, size: int, peers: int):
        self.size = size
        self.proc = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, str(size), str(peers)],
                                     stdout=subprocess.PIPE, text=True)
        port = int(self.proc.stdout.readline())
        self.socks = [socket.create_connection(("127.0.0.1", port)) for _ in range(peers)]
        self.buf = bytearray(size)

    def round_trip(self, payload: bytes) -> float:
        """Send the payload to every peer, then read every echo back (like one round)."""
        t0 = time.perf_counter()
        for s in self.socks:
            s.sendall(payload)
            _recv_exact(s, self.buf)
        return time.perf_counter() - t0

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.proc.wait(timeout=10)


class BenchAggregator:
    """The real aggregator node and ROS grid, driven directly by the benchmark."""

    def __init__(self, run_dir: Path, keys: Path | None = None):
        """`keys`: an authenticated fleet's key folder (`generate_keys`)."""
        overrides = [Parameter("run_dir", value=str(run_dir)),
                     *(Parameter(k, value=v) for k, v in (aggregator_parameters(keys) if keys else {}).items())]
        self.node = AggregatorNode(parameter_overrides=overrides)
        self.executor = MultiThreadedExecutor(num_threads=4)
        self.executor.add_node(self.node)
        self._stopping = threading.Event()  # spun as a node is: a failing callback is logged, not fatal
        self._spinner = threading.Thread(target=spin_serving, args=(self.executor, self.node, self._stopping),
                                         daemon=True)
        self._spinner.start()
        set_task_identity(self.node.run_id, SUPERLINK_NODE_ID)
        self.grid = self.node.make_grid()
        self.started = 0  # robots the benchmark started and waited for

    def wait_for_clients(self, count: int, timeout: float = 300.0) -> None:
        """Until the `count` robots the benchmark started have joined; from then on no others may (see
        `refuse_strangers`)."""
        deadline = time.monotonic() + timeout
        while len(list(self.grid.get_node_ids())) < count:
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {len(list(self.grid.get_node_ids()))} of {count} clients joined")
            time.sleep(0.2)
        self.started = count
        self.refuse_strangers()

    def refuse_strangers(self) -> None:
        """An open fleet admits any robot on the domain, and another fleet's robot would take part in the rounds
        measured: the benchmark stops rather than report them (checked before and after every round)."""
        if (joined := len(list(self.grid.get_node_ids()))) > self.started:
            raise SystemExit(f"flame bench: {joined} robots joined where it started {self.started}: another "
                             f"fleet is on ROS domain {os.environ.get('ROS_DOMAIN_ID', '0')}; stop it, or give the "
                             "benchmark a domain of its own (ROS_DOMAIN_ID=N)")

    def close(self) -> None:
        self._stopping.set()
        self._spinner.join(timeout=SPINNER_STOP_S)
        self.executor.shutdown()
        self.node.destroy_node()


@dataclass
class ProcessUsage:
    """CPU seconds, minor page faults and resident memory (now, and at its peak) of some processes (Linux /proc)."""

    cpu_s: float = 0.0
    faults: int = 0
    rss_mb: float = 0.0
    peak_mb: float = 0.0

    @classmethod
    def of(cls, pids: list[int]) -> ProcessUsage:
        usage, tick = cls(), os.sysconf("SC_CLK_TCK")
        for pid in pids:
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            usage.faults += int(fields[7])
            usage.cpu_s += (int(fields[11]) + int(fields[12])) / tick
            kib = {line.split(":")[0]: int(line.split()[1]) for line in status.splitlines()
                   if line.startswith(("VmRSS:", "VmHWM:"))}
            usage.rss_mb += kib.get("VmRSS", 0) / 1024
            usage.peak_mb += kib.get("VmHWM", 0) / 1024
        return usage

    def __sub__(self, earlier: ProcessUsage) -> ProcessUsage:
        return ProcessUsage(self.cpu_s - earlier.cpu_s, self.faults - earlier.faults, self.rss_mb, self.peak_mb)


_models_made = itertools.count(1)


def _new_model(arrays: ArrayRecord) -> ArrayRecord:
    """The weights in new Arrays, the last one's lowest byte changed, as a new round's model is: nothing
    about it is known yet (a model sent again would cost no hash, see flame_transport.codec.WireRecords, and
    robots would not receive it again)."""
    made = next(_models_made)
    out = {}
    for i, (name, a) in enumerate(arrays.items()):
        data = bytearray(a.data)
        if i == len(arrays) - 1 and len(data) > 128:  # past the .npy header: the last element's least significant byte
            data[-np.dtype(a.dtype).itemsize] ^= made & 0xFF or 1
        out[name] = Array(dtype=a.dtype, shape=tuple(a.shape), stype=a.stype, data=bytes(data))
    return ArrayRecord(out)


def _payload_bytes(arrays: ArrayRecord) -> bytes:
    return b"".join(a.numpy().tobytes() for a in arrays.values())


def _table(rows: list[tuple[str, str]]) -> str:
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"  {name:<{width}}  {value}" for name, value in rows)


def bench_round_trip(agg: BenchAggregator, tcp: TcpEcho, arrays: ArrayRecord, payload: bytes, repeats: int,
                     node_id: int) -> dict:
    ros, tcp_times, parts = [], [], []
    for i in range(repeats + 1):  # the first is a warm-up
        message = Message(RecordDict({"arrays": _new_model(arrays), "config": ConfigRecord({"server-round": 1})}),
                          node_id, "train")
        agg.refuse_strangers()
        t0 = time.perf_counter()
        replies = list(agg.grid.send_and_receive([message], timeout=120))
        elapsed = time.perf_counter() - t0
        agg.refuse_strangers()
        assert replies and not replies[0].has_error(), replies[0].error if replies else "no reply"
        (reply,), (push,) = agg.grid.ledger.drain()
        tcp_s = tcp.round_trip(payload)
        if i:
            ros.append(elapsed)
            tcp_times.append(tcp_s)
            parts.append((push.encode_s + reply.server_decode_s, reply.client_decode_s + reply.client_encode_s,
                          reply.client_compute_s))
    ros_s, tcp_s = statistics.median(ros), statistics.median(tcp_times)
    server_ser = statistics.median(p[0] for p in parts)
    client_ser = statistics.median(p[1] for p in parts)
    compute = statistics.median(p[2] for p in parts)
    transport = max(ros_s - server_ser - client_ser - compute, 1e-9)
    return dict(ros_s=ros_s, tcp_s=tcp_s, server_ser_s=server_ser, client_ser_s=client_ser, compute_s=compute,
                transport_s=transport)


FLOWER_RUN_TIMEOUT_S = 3600.0  # one Flower round; at 20 clients on 2 cores it has taken 8 minutes


def bench_round(agg: BenchAggregator, tcp: TcpEcho, arrays: ArrayRecord, payload: bytes, clients: int,
                robot_pids: list[int], sampled: int | None = None) -> dict:
    """One FedAvg round over `sampled` of the `clients` robots (all by default)."""
    sampled = sampled or clients
    strategy, aggregation = observe_aggregation(
        FedAvg(fraction_train=sampled / clients, fraction_evaluate=0.0, min_available_nodes=clients,
               min_train_nodes=sampled))
    agg.grid.ledger.drain()
    arrays = _new_model(arrays)
    before = ProcessUsage.of([os.getpid()]), ProcessUsage.of(robot_pids)
    agg.refuse_strangers()
    t0 = time.perf_counter()
    strategy.start(grid=agg.grid, initial_arrays=arrays, num_rounds=1, timeout=300)
    wall = time.perf_counter() - t0
    agg.refuse_strangers()
    server_usage, robot_usage = ProcessUsage.of([os.getpid()]) - before[0], ProcessUsage.of(robot_pids) - before[1]
    replies, pushes = agg.grid.ledger.drain()
    accepted = sum(r.accepted for r in replies if r.message_type.startswith("train"))
    server_encode = sum(p.encode_s for p in pushes)
    server_decode = sum(r.server_decode_s for r in replies)
    slowest_client = max(r.client_decode_s + r.client_compute_s + r.client_encode_s for r in replies)
    compute = max(r.client_compute_s for r in replies)
    tcp_s = tcp.round_trip(payload)
    overhead = wall - compute
    return dict(wall_s=wall, accepted=accepted, server_encode_s=server_encode, server_decode_s=server_decode,
                slowest_client_s=slowest_client, compute_s=compute, aggregate_s=aggregation.aggregate_s.get(1, 0.0),
                overhead_s=overhead, tcp_s=tcp_s, server_usage=server_usage, robot_usage=robot_usage,
                referenced=sum(p.referenced_records for p in pushes),
                published_mb=sum(p.bytes_published for p in pushes) / 1e6)


def bench_flower(agg: BenchAggregator, arrays: ArrayRecord, payload: bytes, fleet: int, robot_pids: list[int],
                 clients: int, repeats: int, work: Path, env: dict) -> dict:
    """Rounds of `clients` under Flower's deployment engine, each after a FLAME-ROS round of as many of the
    `fleet` robots (hosted by the processes `robot_pids`, fewer than the robots where fleet hosts hold them),
    and a raw TCP exchange of the same bytes: interleaved, so that both see the same machine."""
    deployment = FlowerDeployment(clients, work / f"flower_{clients}", env)
    tcp = TcpEcho(len(payload), clients)
    flame, flower, tcp_times = [], [], []
    try:
        for i in range(repeats):
            flame.append(bench_round(agg, tcp, arrays, payload, fleet, robot_pids, sampled=clients)["wall_s"])
            flower += deployment.run_rounds(1, timeout_s=FLOWER_RUN_TIMEOUT_S)
            tcp_times.append(tcp.round_trip(payload))
            print(f"  {clients} clients, pass {i + 1}/{repeats}: FLAME-ROS {flame[-1]:.2f} s, "
                  f"Flower {flower[-1]:.2f} s", flush=True)
    finally:
        tcp.close()
        deployment.close()
    return dict(clients=clients, flame_s=statistics.median(flame), flower_s=statistics.median(flower),
                tcp_s=statistics.median(tcp_times))


def _best_of(repeats: int, work) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_signing(arrays: ArrayRecord, work: Path, repeats: int) -> dict:
    """Seconds per message to sign and to check an instruction or reply carrying the whole model,
    and a heartbeat; the checksums every receiver verifies anyway, signed or not (the message's and its
    array record's over the whole model), as baseline."""
    generate_keys(work / "keys", ["bench_0"])
    signer = Signer(load_private_key(work / "keys" / "bench_0.key"))
    message = encode_message(Message(RecordDict({"arrays": arrays, "config": ConfigRecord({"server-round": 1})}),
                                     0, "train"), sender="aggregator", server_round=1)
    beat = Heartbeat(client_id="bench_0", sequence=1, session="s")
    sign_instruction(signer, message, "bench_0")
    sign_heartbeat(signer, beat)
    assert not instruction_refusal(signer.public_key, message, "bench_0")
    n = 200
    return dict(
        checksum_s=_best_of(repeats, lambda: (message_checksum(message.header, message.content, None),
                                              [tensors_digest(r.tensors) for r in message.content.array_records])),
        sign_s=_best_of(repeats, lambda: [sign_reply(signer, message) for _ in range(n)]) / n,
        verify_s=_best_of(repeats, lambda: [reply_refusal(signer.public_key, message, "bench_0")
                                            for _ in range(n)]) / n,
        heartbeat_s=_best_of(repeats, lambda: [(sign_heartbeat(signer, beat),
                                                heartbeat_refusal(signer.public_key, beat))
                                               for _ in range(n)]) / n)


def bench_sealing(arrays: ArrayRecord, repeats: int) -> dict:
    """Seconds to encode and decode a reply carrying the whole model, in clear and sealed for its receiver
    (what a sealing fleet does to every model-carrying instruction and reply)."""
    message = Message(RecordDict({"arrays": arrays, "config": ConfigRecord({"server-round": 1})}), 0, "train")
    payload_key = os.urandom(32)
    route = Route(src_node_id=2, dst_node_id=SUPERLINK_NODE_ID)

    def clear():
        decode_message(encode_message(message, sender="bench_0", server_round=1, copy=False), route)

    def sealed():
        records = sealed_array_records(message.content, payload_key)
        decode_message(encode_message(message, sender="bench_0", server_round=1, array_records=records), route,
                       payload_key=payload_key)

    return dict(clear_s=_best_of(repeats, clear), sealed_s=_best_of(repeats, sealed))


def bench_hashing(payload: bytes, repeats: int) -> dict:
    """Seconds to hash the model's bytes with sha256 (the digest records and messages had before) and with
    BLAKE3 (the codec's now), one thread; and the codec's record digest of an array of those bytes."""
    record = ArrayRecord({"w": Array(np.frombuffer(payload, np.uint8))})
    return dict(sha256_s=_best_of(repeats, lambda: hashlib.sha256(payload).digest()),
                blake3_s=_best_of(repeats, lambda: blake3(payload).digest()),
                codec_s=_best_of(repeats, lambda: wire_record(record)))


def bench_reply_path(arrays: ArrayRecord, repeats: int) -> dict:
    """Seconds of one thread to send and take a reply carrying the whole model, both ends, transport left out:
    inline in the typed action result (encoded, converted and serialized by rclpy at the robot; deserialized,
    converted and decoded at the aggregator), and by reference, as robots send it (the arrays pre-serialized
    as an Update from their own bytes, read straight from the CDR, hashed once and decoded; the small result
    through rclpy as before)."""
    message = Message(RecordDict({"arrays": arrays, "metrics": MetricRecord({"num-examples": 1})}), 0, "train")
    route = Route(src_node_id=2, dst_node_id=SUPERLINK_NODE_ID)
    Response = Instruction.Impl.GetResultService.Response

    def through_rclpy(reply):
        data = serialize_message(Response(status=4, result=Instruction.Result(reply=reply)))
        return deserialize_message(data, Response).result.reply

    def inline():
        decode_message(through_rclpy(encode_message(message, sender="bench_0", server_round=1, copy=False)), route)

    def by_reference():
        wire = wire_record(message.content["arrays"])
        reply = encode_message(message, sender="bench_0", server_round=1,
                               array_records=[reference("arrays", wire.digest)])
        update = record_envelope(Update, "arrays", wire, run_id=0, server_round=1, sender="bench_0",
                                 message_id=reply.header.message_id, reply_to=reply.header.reply_to)
        received = read_record_cdr(record_cdr(update.header, "arrays", wire), Update)
        received.verify()
        decode_message(through_rclpy(reply), route,
                       resolve_reference=lambda _digest_, key: received.decode(key, verified=True))

    return dict(inline_s=_best_of(repeats, inline), by_reference_s=_best_of(repeats, by_reference))


def shared_memory_mb(pid: int) -> float:
    """The shared memory a process has resident (its own Fast DDS segment, and the pages of peers' it read)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssShmem:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _start_rest_of_fleet(args, work: Path, env: dict, payload_bytes: int) -> list[subprocess.Popen]:
    """Robots bench_2 … of the rounds: a process each, or (`--robots-per-host N`) fleet hosts of N robots
    (bench_0 and bench_1, the round trip's, keep their own processes)."""
    ids = list(range(2, args.clients))
    if not args.robots_per_host:
        sized_env = {**env, **segment_env(payload_bytes)}
        return [start_robot_client(f"bench_{i}", TOY_APP, work / "logs", env=sized_env,
                                   node_config=f"partition-id={i}") for i in ids]
    hosts = []
    for host, k in enumerate(range(0, len(ids), args.robots_per_host)):
        hosted = ids[k:k + args.robots_per_host]
        robots_file = work / f"fleet_{host}.yaml"
        robots_file.write_text(yaml.safe_dump({"robots": [
            {"client_id": f"bench_{i}", "client_app": TOY_APP, "node_config": f"partition-id={i}"} for i in hosted]}))
        host_env = {**env, **segment_env(payload_bytes, in_flight=len(hosted))}  # its robots may reply together
        hosts.append(start_node("flame_client", "fleet", work / "logs" / f"fleet_{host}.log", env=host_env,
                                node_name=f"fleet_{host}", robots_file=str(robots_file)))
    return hosts


def _deployment(args) -> str:
    if not args.robots_per_host:
        return "a process per robot"
    return f"bench_0, bench_1 in processes of their own, the rest in fleet hosts of {args.robots_per_host}"


def run_transport_benchmark(args) -> int:
    if args.flower_clients and not 1 <= min(args.flower_clients) <= max(args.flower_clients) <= args.clients:
        raise SystemExit(f"flame bench transport: --flower-clients must be between 1 and --clients ({args.clients}), "
                         f"got {args.flower_clients}")
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", "77")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    keep_large_buffers()  # as run_node does for the aggregator and robot processes
    model = BCPolicy()
    arrays = ArrayRecord(model.state_dict())
    payload = _payload_bytes(arrays)
    print(f"model: BCPolicy at 128x128, {num_parameters(model) / 1e6:.2f} M parameters, {len(payload) / 1e6:.1f} MB")
    work = Path(tempfile.mkdtemp(prefix="flame-bench-"))
    rclpy.init()
    procs: list[subprocess.Popen] = []
    agg = BenchAggregator(work / "run")
    try:
        print("[1/4] round trip aggregator -> client -> aggregator (1 client) ...", flush=True)
        procs.append(start_robot_client("bench_0", TOY_APP, work / "logs", env=env))
        agg.wait_for_clients(1)
        shipped_node, = agg.grid.get_node_ids()
        tcp = TcpEcho(len(payload), 1)
        rt = bench_round_trip(agg, tcp, arrays, payload, args.repeats, shipped_node)
        sized_env = {**env, **segment_env(len(payload))}
        procs.append(start_robot_client("bench_1", TOY_APP, work / "logs", env=sized_env,
                                        node_config="partition-id=1"))
        agg.wait_for_clients(2)
        sized_node, = set(agg.grid.get_node_ids()) - {shipped_node}
        sized = bench_round_trip(agg, tcp, arrays, payload, args.repeats, sized_node)
        tcp.close()
        mb = 2 * len(payload) / 1e6
        print(_table([
            ("ROS 2 round trip (end to end)", f"{rt['ros_s'] * 1e3:8.1f} ms  ({mb / rt['ros_s']:6.0f} MB/s)"),
            ("  serialization, aggregator side", f"{rt['server_ser_s'] * 1e3:8.1f} ms"),
            ("  serialization, client side", f"{rt['client_ser_s'] * 1e3:8.1f} ms"),
            ("  client training (toy)", f"{rt['compute_s'] * 1e3:8.1f} ms"),
            ("  transport (DDS)", f"{rt['transport_s'] * 1e3:8.1f} ms  ({mb / rt['transport_s']:6.0f} MB/s)"),
            ("raw loopback TCP echo, same bytes", f"{rt['tcp_s'] * 1e3:8.1f} ms  ({mb / rt['tcp_s']:6.0f} MB/s)"),
            ("ratio transport / TCP speed", f"{rt['tcp_s'] / rt['transport_s']:8.2f} x"),
            ("ratio end to end / TCP speed", f"{rt['tcp_s'] / rt['ros_s']:8.2f} x"),
            ("client's segment sized to the model: round trip", f"{sized['ros_s'] * 1e3:8.1f} ms  "
             f"(ratio to the shipped 256 MB: {sized['ros_s'] / rt['ros_s']:.2f} x)"),
            ("  shared memory it maps, sized vs shipped", f"{shared_memory_mb(procs[1].pid):8.0f} MB  vs "
             f"{shared_memory_mb(procs[0].pid):.0f} MB ({sized_env[SEGMENT_ENV]} MB asked)"),
        ]))
        print(f"[2/4] FedAvg rounds with {args.clients} clients (trivial training); "
              "starting clients ...", flush=True)
        procs += _start_rest_of_fleet(args, work, env, len(payload))
        agg.wait_for_clients(args.clients)
        tcp = TcpEcho(len(payload), args.clients)
        robot_pids = [p.pid for p in procs]
        # The first round also makes the aggregator's action client and update subscription of every robot and
        # waits for their discovery, once a run; the rounds after it are what the run's other rounds cost.
        first = bench_round(agg, tcp, arrays, payload, args.clients, robot_pids)
        rounds = sorted((bench_round(agg, tcp, arrays, payload, args.clients, robot_pids) for _ in range(args.repeats)),
                        key=lambda r: r["wall_s"])
        rd = rounds[len(rounds) // 2]
        tcp.close()
        print(_table([
            ("first round (each robot's first instruction)", f"{first['wall_s']:7.2f} s  "
             f"(overhead beyond training {first['overhead_s']:.2f} s)"),
            (f"round wall time, median of the {len(rounds)} after it", f"{rd['wall_s']:7.2f} s  "
             f"({rd['accepted']}/{args.clients} updates aggregated; all: "
             f"{', '.join(format(r['wall_s'], '.2f') for r in rounds)} s)"),
            ("  global model published", f"{rd['referenced']} time(s), {rd['published_mb']:.1f} MB "
             "(not once per client)"),
            ("  serialization, aggregator (encode + decode/verify all)",
             f"{rd['server_encode_s'] + rd['server_decode_s']:7.2f} s"),
            ("  slowest client (decode + train + encode)", f"{rd['slowest_client_s']:7.2f} s"),
            ("  aggregation (FedAvg)", f"{rd['aggregate_s']:7.2f} s"),
            ("  overhead beyond training", f"{rd['overhead_s']:7.2f} s"),
            ("raw loopback TCP, same bytes to and from every client", f"{rd['tcp_s']:7.2f} s"),
            ("ratio round overhead / TCP", f"{rd['overhead_s'] / rd['tcp_s']:7.2f} x"),
            ("CPU time in the round: aggregator process", f"{rd['server_usage'].cpu_s:7.2f} s  "
             f"({rd['server_usage'].faults / 1e3:.0f} k page faults, {rd['server_usage'].rss_mb:.0f} MB resident, "
             f"peak {rd['server_usage'].peak_mb:.0f} MB)"),
            (f"  all {len(robot_pids)} robot processes together ({_deployment(args)})",
             f"{rd['robot_usage'].cpu_s:7.2f} s  "
             f"({rd['robot_usage'].faults / 1e3:.0f} k page faults, {rd['robot_usage'].rss_mb:.0f} MB resident, "
             f"peak {rd['robot_usage'].peak_mb:.0f} MB)"),
            ("  CPUs of this machine", f"{os.cpu_count():7d}"),
        ]))
        print("[3/4] per message: authentication (Ed25519), sealing (AES-256-GCM), a reply inline or by reference ...",
              flush=True)
        sg = bench_signing(arrays, work, args.repeats)
        per_exchange = 2 * (sg["sign_s"] + sg["verify_s"])  # instruction and reply, each signed and checked
        print(_table([
            ("sign a model-carrying instruction or reply", f"{sg['sign_s'] * 1e6:8.1f} us"),
            ("check its signature", f"{sg['verify_s'] * 1e6:8.1f} us"),
            ("sign and check a heartbeat", f"{sg['heartbeat_s'] * 1e6:8.1f} us"),
            ("checksums of that message (verified signed or not)", f"{sg['checksum_s'] * 1e6:8.1f} us"),
            ("ratio signing + checking / checksum", f"{(sg['sign_s'] + sg['verify_s']) / sg['checksum_s']:8.4f} x"),
            ("share of the 1-client round trip, per exchange", f"{100 * per_exchange / rt['ros_s']:8.3f} %"),
        ]))
        sl = bench_sealing(arrays, args.repeats)
        added = 2 * (sl["sealed_s"] - sl["clear_s"])  # the model out and the update back, each sealed and opened
        print(_table([
            ("encode + decode a model-carrying message, in clear", f"{sl['clear_s'] * 1e3:8.1f} ms"),
            ("  sealed for its receiver (AES-256-GCM)", f"{sl['sealed_s'] * 1e3:8.1f} ms  "
             f"({len(payload) / 1e6 / max(sl['sealed_s'] - sl['clear_s'], 1e-9):.0f} MB/s sealed and opened)"),
            ("ratio sealed / clear", f"{sl['sealed_s'] / sl['clear_s']:8.2f} x"),
            ("added to the 1-client round trip, per exchange", f"{added * 1e3:8.1f} ms "
             f"({100 * added / rt['ros_s']:.1f} % of it)"),
        ]))
        hs = bench_hashing(payload, args.repeats)
        saved = (args.clients + 1) * (hs["sha256_s"] - hs["blake3_s"])  # each update, and the model, hashed once
        print(_table([
            (f"hash the model's {len(payload) / 1e6:.1f} MB: sha256 (before)", f"{hs['sha256_s'] * 1e3:8.1f} ms"),
            ("  BLAKE3 (records and messages now)", f"{hs['blake3_s'] * 1e3:8.1f} ms  "
             f"(the codec's record digest: {hs['codec_s'] * 1e3:.1f} ms)"),
            ("ratio sha256 / BLAKE3", f"{hs['sha256_s'] / hs['blake3_s']:8.2f} x"),
            (f"aggregator CPU saved per {args.clients}-client round", f"{saved * 1e3:8.1f} ms"),
        ]))
        rp = bench_reply_path(arrays, args.repeats)
        print(_table([
            ("a reply, sent and taken: inline in the action result", f"{rp['inline_s'] * 1e3:8.1f} ms"),
            ("  by reference, its arrays an Update (robots' way)", f"{rp['by_reference_s'] * 1e3:8.1f} ms"),
            ("ratio inline / by reference", f"{rp['inline_s'] / rp['by_reference_s']:8.2f} x"),
        ]))
        flower_clients = sorted(set(args.flower_clients))
        if not flower_clients:
            return 0
        print(f"[4/4] Flower's deployment engine, {', '.join(map(str, flower_clients))} clients, interleaved with "
              "FLAME-ROS rounds ...", flush=True)
        robot_pids = [p.pid for p in procs]
        fl = [bench_flower(agg, arrays, payload, args.clients, robot_pids, n, args.repeats, work, env)
              for n in flower_clients]
        print(_table([(f"{f['clients']} clients: round, FLAME-ROS / Flower deployment / raw TCP",
                       f"{f['flame_s']:7.2f} s / {f['flower_s']:7.2f} s / {f['tcp_s']:5.2f} s  (Flower / FLAME-ROS "
                       f"{f['flower_s'] / f['flame_s']:5.1f} x, FLAME-ROS / TCP {f['flame_s'] / f['tcp_s']:5.1f} x)")
                      for f in fl]))
    finally:
        stop_all(procs)
        agg.close()
        rclpy.try_shutdown()
    return 0
