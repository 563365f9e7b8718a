# Liveness of a robot client, published periodically (best effort) on <aggregator>/heartbeat.

string client_id
# Counts up from 1 within a registration: a heartbeat not newer than the last one taken is a replay.
uint64 sequence
# The challenge of the registration the robot holds (authenticated fleets), binding the heartbeat to it.
string session
# Ed25519 signature over client_id, session and sequence (authenticated fleets); empty in open fleets.
uint8[] signature
