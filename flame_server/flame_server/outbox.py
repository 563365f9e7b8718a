"""What the aggregator sends: instructions, the global models they share, and verdicts.

The aggregator's end of the way a global model travels, as `flame_client.robot_host.ModelCache` is
the robots' end. A push of instructions is encoded here in one pass, before any goes out: each array
record is hashed once (`codec.WireRecords` remembers the records last sent, so the model of a train
push is not hashed again for the evaluate push); a record that several instructions share (the global
model every sampled robot gets) is published once, pre-serialized, on the latched model topic
(`codec.record_cdr`) and the instructions name it by its digest; a record only one instruction
carries goes inline, as views of the Flower Arrays' bytes. In an authenticated fleet every instruction
(for its robot), model and verdict is signed, and in a sealing one every record is sealed
(flame_transport.confidentiality): the global model once per round, its content key in each instruction
sealed for its robot.

Everything here calls down, into flame_transport (codec, trust, the Flower adapter) and flame_msgs;
nothing below calls back. `ros_grid.RosGrid` sends the instructions as action goals and checks the
replies.
"""

from __future__ import annotations

import time
import uuid
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

from flwr.app import Message, RecordDict

from flame_msgs import msg as ros
from flame_transport import confidentiality
from flame_transport.codec import (
    SealedRecord,
    WireRecord,
    WireRecords,
    encode_array_record,
    encode_message,
    record_cdr,
    record_envelope,
    reference,
    seal_record,
    sealed_array_record,
    sealed_reference,
)
from flame_transport.flower_compat import assign_message_id
from flame_transport.names import AGGREGATOR_SENDER
from flame_transport.trust import Signer, sign_instruction, sign_model, sign_verdict

from .run_records import PushStats


def server_round_of(message: Message) -> int:
    """The round a Flower instruction belongs to (its config's "server-round"; 0 if it names none)."""
    if not message.has_content():
        return 0
    for record in message.content.config_records.values():
        value = record.get("server-round")
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return 0


@dataclass(frozen=True)
class _SealedForm:
    """A sealed record of a push, inline or on the model topic: each instruction carries its content key
    sealed for its own robot."""

    key: str
    sealed: SealedRecord
    by_reference: bool

    def for_receiver(self, payload_key: bytes) -> ros.ArrayRecord:
        build = sealed_reference if self.by_reference else sealed_array_record
        return build(self.key, self.sealed, payload_key)


class Outbox:
    """Encodes, references, signs, seals and publishes what the aggregator sends, and counts each push."""

    def __init__(self, model_publisher, verdict_publisher, signer: Signer | None = None, sealing: bool = False):
        self._model_publisher = model_publisher
        self._verdict_publisher = verdict_publisher
        self._signer = signer  # None in an open fleet
        self._sealing = sealing  # every record sealed; each receiver has a payload key
        self._latched_digest = ""  # the record now latched on the model topic
        self._wire_records = WireRecords()  # the records last sent, hashed, for the next push
        # The last records sealed, by their digest in clear: a model sent again (train, then evaluate) is
        # neither sealed again nor published again.
        self._sealed: OrderedDict[str, SealedRecord] = OrderedDict()

    def instructions(self, messages: Sequence[Message], receivers: Sequence[str], *, run_id: int,
                     payload_keys: Sequence[bytes] | None = None) -> tuple[list[ros.FlowerMessage], PushStats]:
        """The push's instructions, sealed (and signed for their receivers), with the shared records on the
        model topic before any instruction naming them goes out; and how the arrays went out. Gives every
        message its id, as Flower's SuperLink does on push. A sealing outbox needs each receiver's payload key."""
        if len(messages) != len(receivers):
            raise ValueError(f"{len(messages)} instructions for {len(receivers)} receivers")
        if self._sealing and (payload_keys is None or len(payload_keys) != len(receivers)):
            raise ValueError("a sealing outbox needs one payload key per receiver")
        started = time.perf_counter()
        stats = PushStats()
        wire_forms = self._array_records([m.content for m in messages if m.has_content()], run_id,
                                         max(map(server_round_of, messages), default=0), stats)
        out = []
        for i, (message, receiver) in enumerate(zip(messages, receivers)):
            assign_message_id(message)
            forms = ([wire_forms[key, id(record)] for key, record in message.content.array_records.items()]
                     if message.has_content() else None)
            records = forms if forms is None or not self._sealing else [f.for_receiver(payload_keys[i])
                                                                           for f in forms]
            instruction = encode_message(message, sender=AGGREGATOR_SENDER, server_round=server_round_of(message),
                                         array_records=records)
            if self._signer is not None:
                sign_instruction(self._signer, instruction, receiver=receiver)
            out.append(instruction)
        stats.encode_s = time.perf_counter() - started
        return out, stats

    def publish_verdict(self, *, run_id: int, server_round: int, client_id: str, reply_id: str,
                        instruction_id: str, accepted: bool, reason: str) -> None:
        """Tell a robot what became of its reply."""
        verdict = ros.UpdateVerdict(
            header=ros.Header(run_id=run_id, round=server_round, sender=AGGREGATOR_SENDER,
                              message_id=str(uuid.uuid4()), created_at=time.time()),
            client_id=client_id, reply_message_id=reply_id, instruction_id=instruction_id, accepted=accepted,
            reason=reason)
        if self._signer is not None:
            sign_verdict(self._signer, verdict)
        self._verdict_publisher.publish(verdict)

    def _array_records(self, contents: list[RecordDict], run_id: int, server_round: int,
                       stats: PushStats) -> dict[tuple[str, int], ros.ArrayRecord | _SealedForm]:
        """Every record of the push in its wire form, by key and identity: inline where one instruction
        carries it, a reference to the model topic where several do; sealed, in a sealing outbox. The
        tensors are never copied here (sealing writes them once, sealed)."""
        users = Counter(id(record) for content in contents for record in content.array_records.values())
        wire_forms: dict[tuple[str, int], ros.ArrayRecord] = {}
        for content in contents:
            for key, record in content.array_records.items():
                if (key, id(record)) in wire_forms:
                    continue
                wire = self._wire_records.get(record)
                shared = users[id(record)] >= 2
                sealed = self._sealed_record(wire, remember=shared) if self._sealing else None
                if shared:
                    stats.bytes_published += self._publish_model(key, sealed.wire if sealed else wire, run_id,
                                                                 server_round, sealed=sealed is not None)
                    stats.referenced_records += 1
                else:
                    stats.inline_records += 1
                if sealed is not None:
                    wire_forms[key, id(record)] = _SealedForm(key, sealed, by_reference=shared)
                elif shared:
                    wire_forms[key, id(record)] = reference(key, wire.digest)
                else:
                    wire_forms[key, id(record)] = encode_array_record(key, record, wire=wire, copy=False)
        return wire_forms

    def _sealed_record(self, wire: WireRecord, remember: bool) -> SealedRecord:
        """`wire` sealed; a shared record sealed before (the model of the last push) is taken as it was."""
        sealed = self._sealed.get(wire.digest)
        if sealed is None:
            sealed = seal_record(wire.tensors)
            if remember:
                self._sealed[wire.digest] = sealed
                while len(self._sealed) > 2:
                    self._sealed.popitem(last=False)
        return sealed

    def _publish_model(self, key: str, wire: WireRecord, run_id: int, server_round: int, sealed: bool) -> int:
        """Latch the record on the model topic unless it is latched already; the bytes sent. The message
        goes out pre-serialized, built from the arrays' own bytes (sealed ones, when `sealed`)."""
        if wire.digest == self._latched_digest:
            return 0
        cipher = confidentiality.CIPHER if sealed else ""
        envelope = record_envelope(ros.GlobalModel, key, wire, run_id=run_id, server_round=server_round,
                                   sender=AGGREGATOR_SENDER, cipher=cipher)
        if self._signer is not None:
            sign_model(self._signer, envelope)
        self._model_publisher.publish(record_cdr(envelope.header, key, wire, cipher))
        self._latched_digest = wire.digest
        return wire.nbytes
