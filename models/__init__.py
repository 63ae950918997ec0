"""Everything that learns: networks and training algorithms."""
