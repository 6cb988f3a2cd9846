"""Workflows that drive the simulator with the model in process: pre-training, closed-loop evaluation, sweeps.

They sit above both the model code (`services.policy`) and the simulator (`clients.sim`); neither imports them.
"""
