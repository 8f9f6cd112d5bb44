"""Runs: the learners a study trains (step-by-step, learned strategy, simulated) and the worker."""
