"""The preprocessing cache (layout and contract: data/README.md)."""
