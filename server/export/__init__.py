"""Export: the study's tables, their codebook and the payments list."""
