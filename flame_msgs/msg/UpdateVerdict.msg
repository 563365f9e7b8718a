# The aggregator's verdict on one reply, so that the robot learns if its update was used.
Header header
string client_id
# Id of the rejected or accepted reply and of the instruction it answered.
string reply_message_id
string instruction_id
bool accepted
# Why it was rejected (empty when accepted).
string reason
