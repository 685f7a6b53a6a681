"""Retrieval: relational features, motion templates, subsequence DTW, classification, MT priors."""
