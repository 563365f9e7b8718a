# One bytes value of a list of them (a Flower ConfigRecord's list[bytes]): ROS messages have no
# sequence of sequences.
uint8[] data
