"""Decision rules for replacing a baseline checkpoint: deltas on intervals, drift."""
