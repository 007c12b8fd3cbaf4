"""Shared pieces of PureDT: the Decision Transformer, datasets and environments, MuJoCo state reset.

Only what every script must agree on lives here (STYLE.md, "What belongs in common/").
The algorithms themselves are in the top-level scripts.
"""
