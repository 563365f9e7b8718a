# A Flower Message in typed form: an instruction (aggregator -> robot) or its reply.
Header header
RecordDict content
# True: this is an error reply; `error` says why and `content` is empty.
bool has_error
Error error
