"""Stacked networks: the n agents and the m critics, each ensemble one set of [members, ...] weights."""
