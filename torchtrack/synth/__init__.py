"""S4-synth: the synthetic HumanEva-II-like benchmark (rig + real motion + cameras + renderer)."""
