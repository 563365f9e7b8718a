# Where a robot client spent an instruction's time (seconds).
float64 decode_s
float64 compute_s
float64 encode_s
