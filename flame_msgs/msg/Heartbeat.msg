# Liveness of a robot client, published periodically (best effort) on <aggregator>/heartbeat.

string client_id
# Counts up from 1 in each robot process: a heartbeat not newer than the last one taken is a replay.
uint64 sequence
# The robot process's incarnation, as it registered: heartbeats of an earlier process are refused.
string session
# Ed25519 signature over client_id, session and sequence (authenticated fleets); empty in open fleets.
uint8[] signature
