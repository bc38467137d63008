"""Training and evaluation data: anny pairs, character groups, splits, samplers."""
