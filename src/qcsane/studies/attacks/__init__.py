"""Attacks by the field's protocol: the eps-ball methods, their searches, robust Sarsa, the grid of a model."""
