"""Workflows that drive the simulator with the model in process: pre-training, closed-loop evaluation, sweeps.

They sit above both the model code (`expres.services.policy`) and the simulator (`expres.clients.sim`); neither imports them.
"""
