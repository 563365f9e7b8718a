# Carried by every federation payload.

# Flower run id.
uint64 run_id
# Federated round the payload belongs to (Flower's "server-round"); 0 outside rounds.
uint32 round
# Client id of the robot that sent it, or "aggregator".
string sender
# Unique id of this message (uuid4).
string message_id
# Id of the instruction this message answers; empty for instructions.
string reply_to
# Flower message type: train, evaluate or query (optionally "<type>.<action>").
string message_type
# Flower group id (free-form grouping chosen by the strategy).
string group_id
# Creation time (Unix seconds) and time-to-live (seconds) as in Flower's Metadata.
float64 created_at
float64 ttl
# BLAKE3 digest (hex) over the whole content: every record's key and payload. Checked on receipt.
string checksum
# Ed25519 signature of the sender in authenticated fleets (flame_transport.trust says what each
# kind of message signs: always the checksum, run id, round, sender and message id); empty in open fleets.
uint8[] signature
