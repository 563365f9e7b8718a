"""Who may speak for whom: Ed25519 keys, the allow-list of robots, and what each message signs.

The wheels' Fast DDS has no DDS security, so trust lives in the application, as Flower's node
authentication does: the aggregator holds an allow-list of robot public keys, every robot holds
the aggregator's public key, and every federation message carries its sender's signature over
the fields that make it unique (its checksum, run id, round, sender and message id, plus the
receiver or the sender's process where a replay could move it elsewhere). `sign_*` and `*_refusal` below are
the one place that says which fields each kind signs; a refusal is "" or the reason, to log.

Key files (`./flame keys generate`): `<name>.key` is a PKCS#8 PEM private key, written 0600 and
refused when group or others may read it; `<name>.pub` the PEM public key; `authorized_keys.yaml`
maps each robot id to its public key (raw, hex).
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
import struct
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from .codec import config_digest
from .errors import short

AGGREGATOR_KEY_NAME = "aggregator"
AUTHORIZED_KEYS_FILE = "authorized_keys.yaml"
CHALLENGE_TTL_S = 60.0  # a registration challenge older than this is refused


class TrustError(ValueError):
    """A key file or allow-list that cannot be used, with what is wrong with it."""


# ----------------------------------------------------------------------------- key files

def private_key_path(directory: Path, name: str) -> Path:
    return Path(directory) / f"{name}.key"


def public_key_path(directory: Path, name: str) -> Path:
    return Path(directory) / f"{name}.pub"


def _public_bytes(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def generate_keys(directory: Path, robot_ids: list[str]) -> list[Path]:
    """A key pair for the aggregator and for every robot, and the allow-list of the robots' public
    keys. Existing key files are never overwritten (a lost private key locks its robot out)."""
    directory = Path(directory)
    names = [AGGREGATOR_KEY_NAME, *robot_ids]
    if len(set(names)) != len(names) or not all(names):
        raise TrustError(f"robot ids must be distinct, non-empty and not '{AGGREGATOR_KEY_NAME}': {robot_ids}")
    existing = [p for n in names for p in (private_key_path(directory, n), public_key_path(directory, n))
                if p.exists()] + [p for p in [directory / AUTHORIZED_KEYS_FILE] if p.exists()]
    if existing:
        raise TrustError(f"{', '.join(map(str, existing[:3]))}{' …' if len(existing) > 3 else ''} already exist; "
                         "key files are never overwritten (move them away first)")
    directory.mkdir(parents=True, exist_ok=True)
    public: dict[str, str] = {}
    written = []
    for name in names:
        key = Ed25519PrivateKey.generate()
        pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
        path = private_key_path(directory, name)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        public_key_path(directory, name).write_bytes(key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
        written += [path, public_key_path(directory, name)]
        if name != AGGREGATOR_KEY_NAME:
            public[name] = _public_bytes(key.public_key()).hex()
    allow_list = directory / AUTHORIZED_KEYS_FILE
    allow_list.write_text("# FLAME-ROS allow-list: robot client id -> Ed25519 public key (raw, hex).\n"
                          + yaml.safe_dump(public, sort_keys=False))
    return [*written, allow_list]


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as err:
        raise TrustError(f"cannot read private key {path}: {err.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TrustError(f"private key {path} is accessible by others (mode {stat.S_IMODE(mode):o}); "
                         f"make it private: chmod 600 {path}")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:
        raise TrustError(f"{path} is not an unencrypted PEM private key: {err}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise TrustError(f"{path} holds a {type(key).__name__}, not an Ed25519 private key")
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise TrustError(f"cannot read public key {path}: {err.strerror}") from None
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as err:
        raise TrustError(f"{path} is not a PEM public key: {err}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise TrustError(f"{path} holds a {type(key).__name__}, not an Ed25519 public key")
    return key


@dataclass(frozen=True)
class AllowList:
    """The robots an authenticated aggregator admits: id -> public key, and for those the operator
    vouches for, how many samples each trains on (FedAvg weighs a reply by the count it claims; a
    key proves who a robot is, not that its claims are true)."""

    keys: dict[str, Ed25519PublicKey]
    num_examples: dict[str, int]


def load_allow_list(path: str | Path) -> AllowList:
    """The allow-list YAML: `robot_id: <public key hex>`, or `robot_id: {key: <hex>, num_examples: N}`.
    Two robots sharing one key are refused (one key holder could then speak for both)."""
    path = Path(path)
    try:
        entries = yaml.safe_load(path.read_text())
    except OSError as err:
        raise TrustError(f"cannot read the allow-list {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise TrustError(f"the allow-list {path} is not YAML: {err}") from None
    if not isinstance(entries, dict) or not entries:
        raise TrustError(f"the allow-list {path} must map robot ids to public keys (hex); it holds "
                         f"{type(entries).__name__}")
    keys: dict[str, Ed25519PublicKey] = {}
    counts: dict[str, int] = {}
    seen: dict[bytes, str] = {}
    for robot_id, value in entries.items():
        robot_id = str(robot_id)
        if isinstance(value, dict):
            unknown = sorted(set(value) - {"key", "num_examples"})
            if unknown or "key" not in value:
                raise TrustError(f"the allow-list {path}: '{robot_id}' must hold key (and may hold num_examples); "
                                 f"it holds {', '.join(map(str, value)) or 'nothing'}")
            count = value.get("num_examples")
            if count is not None:
                if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                    raise TrustError(f"the allow-list {path}: num_examples of '{robot_id}' must be a positive "
                                     f"integer, got {short(repr(count), 40)}")
                counts[robot_id] = count
            value = value["key"]
        try:
            raw = bytes.fromhex(str(value))
            keys[robot_id] = Ed25519PublicKey.from_public_bytes(raw)
        except ValueError:
            raise TrustError(f"the allow-list {path}: the key of '{robot_id}' is not 32 bytes of hex") from None
        if raw in seen:
            raise TrustError(f"the allow-list {path}: '{seen[raw]}' and '{robot_id}' share one public key")
        seen[raw] = robot_id
    return AllowList(keys, counts)


def load_authorized_keys(path: str | Path) -> dict[str, Ed25519PublicKey]:
    """The allow-list's robot id -> public key."""
    return load_allow_list(path).keys


# ----------------------------------------------------------------------------- signatures

def _signed_bytes(kind: str, fields: tuple) -> bytes:
    """Length-prefixed fields behind a domain tag, so that no signature of one kind of message
    (or one field split) can be passed off as another."""
    parts = [f"flame-ros/{kind}".encode(), *(str(f).encode() for f in fields)]
    return b"".join(struct.pack("<Q", len(p)) + p for p in parts)


@dataclass(frozen=True)
class Signer:
    key: Ed25519PrivateKey

    def sign(self, kind: str, *fields) -> bytes:
        return self.key.sign(_signed_bytes(kind, fields))

    @property
    def public_key(self) -> Ed25519PublicKey:
        return self.key.public_key()


def verify(key: Ed25519PublicKey, signature, kind: str, *fields) -> bool:
    try:
        key.verify(bytes(signature), _signed_bytes(kind, fields))
        return True
    except (InvalidSignature, ValueError):
        return False


# What each kind of message signs (headers are flame_msgs/Header; `receiver` is a client id).

def _instruction_fields(h, receiver: str) -> tuple:
    return h.checksum, h.run_id, h.round, h.sender, h.message_id, h.message_type, receiver


def _reply_fields(h) -> tuple:
    return h.checksum, h.run_id, h.round, h.sender, h.message_id, h.reply_to


def _model_fields(msg) -> tuple:
    h = msg.header
    return msg.arrays.digest, h.run_id, h.round, h.sender, h.message_id, msg.arrays.cipher


def _update_fields(msg) -> tuple:
    h = msg.header
    return msg.arrays.digest, h.run_id, h.round, h.sender, h.message_id, h.reply_to, msg.arrays.cipher


def _verdict_fields(msg) -> tuple:
    h = msg.header
    return (h.run_id, h.round, h.sender, h.message_id, msg.client_id, msg.reply_message_id, msg.instruction_id,
            msg.accepted, msg.reason)


def _heartbeat_fields(msg) -> tuple:
    return msg.client_id, msg.session, msg.sequence


def registration_fields(request) -> tuple:
    return (request.challenge, request.client_id, request.task, request.env_id, request.num_samples,
            request.instruction_action, request.update_topic, request.incarnation,
            bytes(request.encryption_key).hex())


def registration_answer_fields(request, response) -> tuple:
    return (request.challenge, request.client_id, request.incarnation, response.accepted, response.reason,
            response.node_id, response.run_id, response.epoch, config_digest(response.run_config),
            bytes(response.encryption_key).hex())


def sign_instruction(signer: Signer, message, receiver: str) -> None:
    message.header.signature = signer.sign("instruction", *_instruction_fields(message.header, receiver))


def sign_reply(signer: Signer, message) -> None:
    message.header.signature = signer.sign("reply", *_reply_fields(message.header))


def sign_model(signer: Signer, msg) -> None:
    msg.header.signature = signer.sign("model", *_model_fields(msg))


def sign_update(signer: Signer, msg) -> None:
    msg.header.signature = signer.sign("update", *_update_fields(msg))


def sign_verdict(signer: Signer, msg) -> None:
    msg.header.signature = signer.sign("verdict", *_verdict_fields(msg))


def sign_heartbeat(signer: Signer, msg) -> None:
    msg.signature = signer.sign("heartbeat", *_heartbeat_fields(msg))


def sign_registration(signer: Signer, request) -> None:
    request.signature = signer.sign("register", *registration_fields(request))


def sign_registration_answer(signer: Signer, request, response) -> None:
    response.signature = signer.sign("registered", *registration_answer_fields(request, response))


def _unsigned_or_forged(signature, what: str) -> str:
    return f"{what} is unsigned" if not len(signature) else f"{what} carries a signature that does not verify"


def instruction_refusal(key: Ed25519PublicKey, message, receiver: str) -> str:
    h = message.header
    if verify(key, h.signature, "instruction", *_instruction_fields(h, receiver)):
        return ""
    return _unsigned_or_forged(h.signature, f"instruction {h.message_id[:64]!r}") + " by the aggregator's key"


def reply_refusal(key: Ed25519PublicKey, message, client_id: str) -> str:
    h = message.header
    if verify(key, h.signature, "reply", *_reply_fields(h)):
        return ""
    return _unsigned_or_forged(h.signature, f"reply {h.message_id[:64]!r}") + f" by the key of '{client_id}'"


def model_refusal(key: Ed25519PublicKey, msg) -> str:
    if verify(key, msg.header.signature, "model", *_model_fields(msg)):
        return ""
    return _unsigned_or_forged(msg.header.signature, f"global model of round {msg.header.round}") + \
        " by the aggregator's key"


def update_refusal(key: Ed25519PublicKey, msg, client_id: str) -> str:
    if verify(key, msg.header.signature, "update", *_update_fields(msg)):
        return ""
    return _unsigned_or_forged(msg.header.signature, f"update of round {msg.header.round}") + \
        f" by the key of '{client_id}'"


def verdict_refusal(key: Ed25519PublicKey, msg) -> str:
    if verify(key, msg.header.signature, "verdict", *_verdict_fields(msg)):
        return ""
    return _unsigned_or_forged(msg.header.signature, f"verdict on reply {msg.reply_message_id[:64]!r}") + \
        " by the aggregator's key"


def heartbeat_refusal(key: Ed25519PublicKey, msg) -> str:
    if verify(key, msg.signature, "heartbeat", *_heartbeat_fields(msg)):
        return ""
    return _unsigned_or_forged(msg.signature, f"heartbeat of '{msg.client_id[:64]}'")


def registration_refusal(key: Ed25519PublicKey, request) -> str:
    if verify(key, request.signature, "register", *registration_fields(request)):
        return ""
    return _unsigned_or_forged(request.signature, f"registration as '{request.client_id[:64]}'") + \
        " by that robot's key"


def registration_answer_refusal(key: Ed25519PublicKey, request, response) -> str:
    if verify(key, response.signature, "registered", *registration_answer_fields(request, response)):
        return ""
    return _unsigned_or_forged(response.signature, "the registration answer") + " by the aggregator's key"


# ----------------------------------------------------------------------------- challenges and replays

class Challenges:
    """Registration challenges without per-request state: `<time>.<nonce>.<mac>`, MAC'd with a
    secret of this process, so a flood of first calls costs no memory. A challenge is good for
    one registration within CHALLENGE_TTL_S (a replayed registration is refused)."""

    def __init__(self, ttl_s: float = CHALLENGE_TTL_S):
        self._secret = secrets.token_bytes(32)
        self._ttl_s = ttl_s
        self._used: dict[str, float] = {}

    def _mac(self, client_id: str, issued: str, nonce: str) -> str:
        return hmac.new(self._secret, _signed_bytes("challenge", (client_id, issued, nonce)), "sha256").hexdigest()

    def issue(self, client_id: str) -> str:
        issued, nonce = str(int(time.time())), secrets.token_hex(8)
        return f"{issued}.{nonce}.{self._mac(client_id, issued, nonce)}"

    def redeem(self, client_id: str, challenge: str) -> str:
        """"" and the challenge is spent, or why it is no good."""
        now = time.time()
        self._used = {c: t for c, t in self._used.items() if now - t < 2 * self._ttl_s}
        try:
            issued, nonce, mac = challenge.split(".")
            age = now - int(issued)
        except ValueError:
            return "the challenge is malformed"
        if not hmac.compare_digest(mac, self._mac(client_id, issued, nonce)):
            return f"the challenge was not issued to '{client_id[:64]}' by this aggregator"
        if not -5 <= age <= self._ttl_s:
            return f"the challenge is {age:.0f} s old (at most {self._ttl_s:g} s)"
        if challenge in self._used:
            return "the challenge was already used (a replayed registration)"
        self._used[challenge] = now
        return ""


class SeenIds:
    """The last `size` message ids taken, to refuse replays of a message already served."""

    def __init__(self, size: int = 1024):
        self._ids: OrderedDict[str, None] = OrderedDict()
        self._size = size

    def add(self, message_id: str) -> bool:
        """True when new (and now remembered); False for a repeat."""
        if message_id in self._ids:
            return False
        self._ids[message_id] = None
        while len(self._ids) > self._size:
            self._ids.popitem(last=False)
        return True


# ----------------------------------------------------------------------------- a node's keys

@dataclass(frozen=True)
class AggregatorKeys:
    """The aggregator's own key and the allow-list of robots it admits."""

    signer: Signer
    robots: dict[str, Ed25519PublicKey]
    allow_list: str  # where the allow-list came from, for messages
    num_examples: dict[str, int] = field(default_factory=dict)  # the operator's counts, where stated

    @classmethod
    def load(cls, private_key: str, authorized_keys: str) -> AggregatorKeys | None:
        """None for an open fleet (neither file given); TrustError for one without the other."""
        if not private_key and not authorized_keys:
            return None
        if not (private_key and authorized_keys):
            raise TrustError("an authenticated aggregator needs both private_key (its own key, to sign what it "
                             "sends) and authorized_keys (the robots it admits); `./flame keys generate` makes both")
        allowed = load_allow_list(authorized_keys)
        return cls(Signer(load_private_key(private_key)), allowed.keys, authorized_keys, allowed.num_examples)


@dataclass(frozen=True)
class RobotKeys:
    """A robot's own key and the aggregator's public key, the only one it takes orders from."""

    signer: Signer
    aggregator: Ed25519PublicKey

    @classmethod
    def load(cls, private_key: str, aggregator_key: str) -> RobotKeys | None:
        if not private_key and not aggregator_key:
            return None
        if not (private_key and aggregator_key):
            raise TrustError("an authenticated robot needs both private_key (its own key) and aggregator_key (the "
                             "aggregator's public key, e.g. KEYS/aggregator.pub)")
        return cls(Signer(load_private_key(private_key)), load_public_key(aggregator_key))


# ----------------------------------------------------------------------------- a fleet's key folder

def aggregator_parameters(directory: Path) -> dict[str, str]:
    """The aggregator's node parameters for the keys in `directory` (as `generate_keys` writes them)."""
    return {"private_key": str(private_key_path(directory, AGGREGATOR_KEY_NAME)),
            "authorized_keys": str(Path(directory) / AUTHORIZED_KEYS_FILE)}


def robot_parameters(directory: Path, client_id: str) -> dict[str, str]:
    """A robot client's node parameters for its keys in `directory`."""
    return {"private_key": str(private_key_path(directory, client_id)),
            "aggregator_key": str(public_key_path(directory, AGGREGATOR_KEY_NAME))}


def ensure_keys(directory: Path, robot_ids: list[str]) -> None:
    """Keys for this fleet in `directory`: generated when absent, reused when they cover every robot."""
    allow_list = Path(directory) / AUTHORIZED_KEYS_FILE
    if not allow_list.exists():
        generate_keys(directory, robot_ids)
        return
    missing = sorted(set(robot_ids) - set(load_authorized_keys(allow_list)))
    if missing:
        raise TrustError(f"{allow_list} lists no key for {', '.join(missing[:5])}; use a fresh run folder")
