# One named array of a Flower ArrayRecord (e.g. one entry of a torch state_dict).

# Entry name, e.g. "cnn.0.weight".
string name
# NumPy dtype name: float32, float64, float16, int64, int32, int16, int8, uint8, bool.
string dtype
# Dimensions in C (row-major) order; empty for a scalar.
uint64[] shape
# The elements, raw, little-endian, C order: exactly prod(shape) * itemsize bytes.
uint8[] data
