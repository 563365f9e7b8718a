# A robot's reply arrays (its trained weights), sent once on its host's update topic
# (<host node>/updates) just before the reply, which names them by ArrayRecord.digest with
# by_reference set. header.message_id is the reply's id and header.reply_to the instruction's;
# header.signature is the robot's, in authenticated fleets (flame_transport.trust).
Header header
ArrayRecord arrays
