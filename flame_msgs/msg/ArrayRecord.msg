# A Flower ArrayRecord (a model's weights, an update) under its key in the RecordDict.

# Key of this record in the RecordDict, e.g. "arrays".
string key
# The arrays, in the record's order. Empty when by_reference is true.
Tensor[] tensors
# BLAKE3 digest (hex) over every tensor's name, dtype, shape and data, in order.
# The receiver recomputes it and rejects the record on mismatch.
string digest
# True: the tensors travel on a topic of their own, once (an instruction's on the latched model topic,
# flame_msgs/GlobalModel; a reply's on its robot host's update topic, flame_msgs/Update);
# this record names them by digest instead of carrying a copy.
bool by_reference
# Confidential fleets (flame_transport.confidentiality): "aes-256-gcm" when each tensor's data is sealed
# (its bytes and a 16-byte tag) under the record's content key; "" when the data is in clear.
string cipher
# The record's content key sealed for the receiver (nonce, sealed key, tag); empty on the model and update
# topics, where every message naming the record carries it for its receiver.
uint8[] sealed_key
