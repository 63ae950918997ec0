"""Reports for people: figures and documents built from metric records and diagnostics."""
