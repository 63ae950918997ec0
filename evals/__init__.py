"""Everything that judges: OPE, scorecards, gates, drift, reports."""
