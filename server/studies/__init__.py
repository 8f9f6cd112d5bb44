"""Studies: creating, configuring and watching a study (the experimenter's side)."""
