# A Flower MetricRecord (int/float scalars and lists), e.g. {"num-examples": 90, "train_loss": 0.01}.
string key
NamedValue[] entries
