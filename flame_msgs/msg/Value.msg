# A typed metric or config value (like rcl_interfaces/ParameterValue).
# Exactly the field named by `type` is meaningful.

uint8 TYPE_BOOL=1
uint8 TYPE_INTEGER=2
uint8 TYPE_DOUBLE=3
uint8 TYPE_STRING=4
uint8 TYPE_BYTES=5
uint8 TYPE_BOOL_ARRAY=6
uint8 TYPE_INTEGER_ARRAY=7
uint8 TYPE_DOUBLE_ARRAY=8
uint8 TYPE_STRING_ARRAY=9
uint8 TYPE_BYTES_ARRAY=10
# Integers above int64's range, up to 2^64 - 1 (Flower sends those as uint64).
uint8 TYPE_UNSIGNED=11
uint8 TYPE_UNSIGNED_ARRAY=12

uint8 type
bool bool_value
int64 integer_value
float64 double_value
string string_value
uint8[] bytes_value
bool[] bool_array_value
int64[] integer_array_value
float64[] double_array_value
string[] string_array_value
Bytes[] bytes_array_value
uint64 unsigned_value
uint64[] unsigned_array_value
