# Arrays sent once to all selected clients of a round on a latched (transient_local) topic;
# instructions name them by ArrayRecord.digest with by_reference set.
Header header
ArrayRecord arrays
