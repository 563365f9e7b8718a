# A Flower ConfigRecord (bool/int/float/str/bytes scalars and lists), e.g. {"server-round": 3, "lr": 1e-4}.
string key
NamedValue[] entries
