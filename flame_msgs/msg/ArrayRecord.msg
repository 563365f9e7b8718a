# A Flower ArrayRecord (a model's weights, an update) under its key in the RecordDict.

# Key of this record in the RecordDict, e.g. "arrays".
string key
# The arrays, in the record's order. Empty when by_reference is true.
Tensor[] tensors
# sha256 (hex) over every tensor's name, dtype, shape and data, in order.
# The receiver recomputes it and rejects the record on mismatch.
string sha256
# True: the tensors travel once on the latched model topic (flame_msgs/GlobalModel);
# this record names them by sha256 instead of carrying a copy.
bool by_reference
