# Arrays sent once to all selected clients of a round on a latched (transient_local) topic;
# instructions name them by ArrayRecord.sha256 with by_reference set.
Header header
ArrayRecord arrays
