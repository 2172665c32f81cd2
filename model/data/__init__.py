"""Data: the ETH/UCY reader and layout, readers of other formats, splits, windows, social context and a synthetic
generator."""
