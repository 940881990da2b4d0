"""Training data for the monocular network: crops, normalised targets, the label cache."""
