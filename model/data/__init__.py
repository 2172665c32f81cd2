"""Data: the ETH/UCY reader, splits, windows, social context and a synthetic generator."""
