"""Confidential payloads: weights only the robot they go to and the aggregator can read.

Signatures (flame_transport.trust) say who sent a message; anyone on the DDS domain still reads what it
carries. With keys on, every array record that carries weights is sealed:

- **Payload keys, one per robot process and aggregator process.** At registration each side adds a fresh
  X25519 public key of its process to the message it signs (the request, the answer); both derive the same
  32-byte payload key from the X25519 secret with HKDF-SHA256 over the run, the robot, its incarnation and
  the aggregator's epoch. A restart on either side means a new registration and a new key.
- **A content key per record.** A record's tensors are sealed with AES-256-GCM under a key of its own,
  drawn fresh for each record (tensor i under nonce i, its name, dtype and shape as associated data), and
  the content key travels sealed under the receiver's payload key (`ArrayRecord.sealed_key`, bound to the
  record's digest). The global model is sealed once per round and published once; every instruction that
  names it carries its content key sealed for its robot.
- Metric and config records travel in clear, as do array names, dtypes and shapes: a listener learns the
  model's layout and the metrics, not the weights.
"""

from __future__ import annotations

import os
import struct

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

CIPHER = "aes-256-gcm"  # ArrayRecord.cipher of a sealed record; "" in clear
KEY_BYTES = 32
NONCE_BYTES = 12
TAG_BYTES = 16  # what sealing adds to each tensor's bytes
PUBLIC_KEY_BYTES = 32


class SealError(ValueError):
    """What cannot be sealed or opened, and why."""


def _tagged(kind: str, *fields) -> bytes:
    """Length-prefixed fields behind a domain tag (as trust's signatures), so no field boundary can shift."""
    parts = [f"flame-ros/{kind}".encode(), *(f if isinstance(f, bytes) else str(f).encode() for f in fields)]
    return b"".join(struct.pack("<Q", len(p)) + p for p in parts)


class PayloadKeyPair:
    """A process's X25519 key for agreeing payload keys: drawn at start, never written anywhere."""

    def __init__(self):
        self._private = X25519PrivateKey.generate()
        self.public_bytes = self._private.public_key().public_bytes(serialization.Encoding.Raw,
                                                                    serialization.PublicFormat.Raw)

    def agree(self, peer_public: bytes, *, run_id: int, client_id: str, incarnation: str, epoch: str) -> bytes:
        """The payload key shared with the peer whose public key this is (SealError for one that is no key)."""
        peer_public = bytes(peer_public)
        if len(peer_public) != PUBLIC_KEY_BYTES:
            raise SealError(f"an encryption key of {len(peer_public)} bytes (X25519 keys have {PUBLIC_KEY_BYTES})")
        try:
            secret = self._private.exchange(X25519PublicKey.from_public_bytes(peer_public))
        except ValueError as err:  # a low-order point gives an all-zero secret, which cryptography refuses
            raise SealError(f"an unusable encryption key ({err})") from None
        return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=None,
                    info=_tagged("payload-key", run_id, client_id, incarnation, epoch)).derive(secret)


def new_content_key() -> bytes:
    return os.urandom(KEY_BYTES)


def tensor_aad(name: str, dtype: str, shape) -> bytes:
    return _tagged("tensor", name, dtype, ",".join(map(str, shape)))


def seal_tensors(content_key: bytes, tensors) -> list[bytes]:
    """Each (name, dtype, shape, data) sealed: its bytes and their tag. The key must be fresh for these tensors
    (nonce i is used for tensor i under every key)."""
    aead = AESGCM(content_key)
    return [aead.encrypt(i.to_bytes(NONCE_BYTES, "little"), data, tensor_aad(name, dtype, shape))
            for i, (name, dtype, shape, data) in enumerate(tensors)]


def open_tensors(content_key: bytes, tensors) -> list[bytes]:
    """Each sealed (name, dtype, shape, data)'s plaintext bytes (SealError naming the first that does not open)."""
    aead = AESGCM(content_key)
    out = []
    for i, (name, dtype, shape, data) in enumerate(tensors):
        try:
            out.append(aead.decrypt(i.to_bytes(NONCE_BYTES, "little"), data, tensor_aad(name, dtype, shape)))
        except InvalidTag:
            raise SealError(f"array '{name[:80]}' does not open with the record's key (tampered with, or "
                            "sealed for someone else)") from None
    return out


def seal_content_key(payload_key: bytes, content_key: bytes, record_digest: str) -> bytes:
    """A record's content key for one receiver: a random nonce, then the sealed key, bound to the record."""
    nonce = os.urandom(NONCE_BYTES)
    return nonce + AESGCM(payload_key).encrypt(nonce, content_key, _tagged("content-key", record_digest))


def open_content_key(payload_key: bytes, sealed, record_digest: str) -> bytes:
    sealed = bytes(sealed)
    if len(sealed) != NONCE_BYTES + KEY_BYTES + TAG_BYTES:
        raise SealError(f"its sealed key holds {len(sealed)} bytes, not {NONCE_BYTES + KEY_BYTES + TAG_BYTES}")
    try:
        return AESGCM(payload_key).decrypt(sealed[:NONCE_BYTES], sealed[NONCE_BYTES:],
                                           _tagged("content-key", record_digest))
    except InvalidTag:
        raise SealError("its key is not sealed for this receiver's payload key (sealed for another process, "
                        "or tampered with)") from None
