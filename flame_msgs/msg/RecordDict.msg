# The content of a Flower Message: its array, metric and config records, by key.
ArrayRecord[] array_records
MetricRecord[] metric_records
ConfigRecord[] config_records
