# Liveness of a robot client, published periodically.

uint8 STATE_IDLE=0
uint8 STATE_BUSY=1

builtin_interfaces/Time stamp
string client_id
uint64 node_id
uint8 state
# Id of the instruction being served while busy.
string current_message_id
