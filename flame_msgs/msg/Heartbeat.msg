# Liveness of a robot client, published periodically (best effort) on <aggregator>/heartbeat.

string client_id
