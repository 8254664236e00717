"""Leaf package shared by every stage (pipeline, model, train, sim_eval): exit codes, the one CLI library,
LIBERO's offline setup. It imports no other project package."""
