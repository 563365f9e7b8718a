# Why a message could not be served or was rejected (Flower's Error).
int64 code
string reason
