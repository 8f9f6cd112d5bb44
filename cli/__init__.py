"""The `legibility` command: the one place that imports legibility, server and analysis."""
