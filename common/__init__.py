"""What every package may import: the error base class, settings checks, the program wrapper,
config-group files and progress bars (common/README.md)."""
