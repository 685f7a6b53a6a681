"""Metrics against ground truth (HumanEva protocol), tables, figures, TensorBoard."""
