# One entry of a metric or config record.
string key
Value value
